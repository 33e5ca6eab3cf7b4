"""The TOML writer reads back to the same dict (tomllib is the reference), on every shipped config
and on random nested configs (hypothesis); dotted-key edits and their errors."""
import glob
import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qftjax.config.toml_write import dumps, provenance_header, set_dotted
from qftjax.errors import QFTInputError

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted(glob.glob(str(ROOT / "sims/configs/*.toml")) + glob.glob(str(ROOT / "qftjax/configs/*.toml"))))
def test_shipped_configs_round_trip(path):
    d = tomllib.loads(Path(path).read_text())
    assert tomllib.loads(dumps(d, "a header\nof two lines")) == d


keys = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")), min_size=1, max_size=8)
scalars = st.one_of(st.booleans(), st.integers(-2**63, 2**63 - 1), st.text(max_size=10),
                    st.floats(allow_nan=False))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(keys, inner, max_size=3),
                      max_leaves=12)
tables = st.recursive(st.dictionaries(keys, values, max_size=4),
                      lambda inner: st.dictionaries(keys, inner | st.lists(inner, min_size=1, max_size=2), max_size=3),
                      max_leaves=8)


@settings(max_examples=150, deadline=None)
@given(tables)
def test_random_tables_round_trip(d):
    assert tomllib.loads(dumps(d)) == d


def test_non_finite_floats():
    d = tomllib.loads(dumps({"a": math.inf, "b": -math.inf, "c": {"x": [1.5, 2]}}))
    assert d["a"] == math.inf and d["b"] == -math.inf and d["c"] == {"x": [1.5, 2]}


def test_set_dotted_edits_and_errors():
    d = {"vehicle": {"mass": {"nominal": 1.5, "range": [1.4, 1.6]}}, "specs": [{"weight": 1.2}]}
    assert set_dotted(d, "vehicle.mass.range.1", 1.7) == 1.6 and d["vehicle"]["mass"]["range"] == [1.4, 1.7]
    assert set_dotted(d, "specs.0.weight", 1.5) == 1.2
    assert set_dotted(d, "certify.seed", 9) is None and d["certify"] == {"seed": 9}
    with pytest.raises(QFTInputError, match="list index 0..0"):
        set_dotted(d, "specs.3.weight", 1.0)
    set_dotted(d, "vehicle.iyy", 0.03)
    with pytest.raises(QFTInputError, match="holds a value"):
        set_dotted(d, "vehicle.iyy.range", [0.02, 0.04])
    with pytest.raises(QFTInputError, match="dotted key"):
        set_dotted(d, "vehicle..mass", 1)


def test_provenance_header_keeps_the_recon_flag():
    assert "[RECON]" in provenance_header("x = 1  # [RECON]") and provenance_header("x = 1") == ""
