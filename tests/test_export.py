"""Export: SOS and the generated C header (compiled with the system cc) vs the Python discrete
controller (scipy lfilter of the verifier's Tustin/filter realisation) on a random input."""
import shutil
import subprocess

import numpy as np
import pytest
import scipy.signal

from qftjax.linear.tf import TransferFunction as TF
from qftjax.loop import SampledLoop
from optimize.export import discrete_parts, export_c_header, export_json, sos_step, to_sos

C = TF([0.2, 0.5, 0.1], [1.0, 0.0])
F = TF([8.0, 20.0], [1.0, 17.0, 20.0])


def _ref(x_ref, y_meas):
    Gd, Fd = discrete_parts(C, F, SampledLoop(400.0, 20.0))
    rf = scipy.signal.lfilter(np.asarray(Fd.num), np.asarray(Fd.den), x_ref)
    return scipy.signal.lfilter(np.asarray(Gd.num), np.asarray(Gd.den), rf - y_meas)


def test_sos_reproduces_transfer_function():
    Gd, _ = discrete_parts(C, F)
    x = np.random.default_rng(0).normal(size=400)
    ref = scipy.signal.lfilter(np.asarray(Gd.num), np.asarray(Gd.den), x)
    np.testing.assert_allclose(sos_step(to_sos(Gd), x), ref, rtol=1e-9, atol=1e-9)
    js = export_json(C, F)
    assert js["rate_hz"] == 400.0 and len(js["controller"]["sos"][0]) == 6


@pytest.mark.skipif(shutil.which("cc") is None, reason="no system C compiler")
def test_c_header_matches_python(tmp_path):
    (tmp_path / "qft_controller.h").write_text(export_c_header(C, F, SampledLoop(400.0, 20.0)))
    rng = np.random.default_rng(3)
    r, y = rng.normal(size=500), rng.normal(size=500)
    np.savetxt(tmp_path / "in.txt", np.stack([r, y], 1), fmt="%.17g")
    (tmp_path / "main.c").write_text("""#include <stdio.h>
#include "qft_controller.h"
int main(void) { qft_state_t s; double r, y; qft_reset(&s);
  FILE *f = fopen("in.txt", "r");
  while (fscanf(f, "%lf %lf", &r, &y) == 2) printf("%.17g\\n", qft_step(&s, r, y));
  fclose(f); return 0; }
""")
    subprocess.run(["cc", "-std=c99", "-O2", "-Wall", "-Werror", "-o", "prog", "main.c"], cwd=tmp_path, check=True)
    out = subprocess.run(["./prog"], cwd=tmp_path, check=True, capture_output=True, text=True).stdout
    got = np.array([float(v) for v in out.split()])
    np.testing.assert_allclose(got, _ref(r, y), rtol=1e-9, atol=1e-9)
