"""Per-plant verdicts equal the classical verifier's worst plant on the same samples."""
import numpy as np
import pytest

from qftjax.plant_verdicts import plant_verdicts
from qftjax.verify import verification_samples, verify
from sims.study import load_study


def test_per_plant_margins_match_verifier():
    st = load_study("paper")
    p = st.problem
    ts = p.template_samples()
    r = verify(p.plant, p.controller, p.prefilter, list(p.specs), template_samples=ts,
               design_omegas=p.frequencies_rad_s, n_random=40, seed=3, loop=st.loop).to_json()
    v = plant_verdicts(p.plant, p.controller, p.prefilter, p.specs, verification_samples(p.plant, ts, 40, 3),
                       p.frequencies_rad_s, 400, st.loop)
    for part, rr in (("continuous", r), ("sampled", r["discrete"])):
        for sp in rr["specs"]:
            assert v[part]["margins_db"][sp["name"]].min() == pytest.approx(sp["worst_margin_db"], abs=1e-12)
            bad = int(np.sum(v[part]["margins_db"][sp["name"]] < -1e-9))
            assert bad == sp["n_violating_plants"]
        assert v[part]["phase_margin_deg"].min() == pytest.approx(rr["stability"]["min_phase_margin_deg"], abs=1e-9)
        assert bool(v[part]["stable"].all()) == rr["stability"]["all_stable"]
        assert bool(v[part]["passed"].all()) == all(s["passed"] for s in rr["specs"]) and rr["stability"]["all_stable"]
