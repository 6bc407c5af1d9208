"""The packaged robust-push scenario and the report's robustness figure (short runs)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dipctl.report import is_robustness_case, nominal_variant, write_report
from dipctl.scenario import load_scenario


def short(name: str, duration: float = 1.5):
    sc = load_scenario(name)
    return sc.model_copy(update={"simulation": sc.simulation.model_copy(
        update={"duration": duration})})


def test_packaged_robust_push_is_the_issue_s_case():
    sc = load_scenario("robust-push")
    (load,) = sc.disturbance_loads()
    assert (load.start, load.end, load.force) == (0.5, pytest.approx(0.6), 5.0)
    assert sc.measurement.states == ("cart", "theta1", "theta2")
    np.testing.assert_allclose(sc.measurement.noise_std(),
                               [0.001, np.radians(0.1), np.radians(0.1)])
    assert sc.measurement.estimator == "kalman"
    nominal, true = sc.plant_parameters(), sc.true_plant_parameters()
    assert true.link2_mass == pytest.approx(1.1 * nominal.link2_mass)
    assert sc.controllers == ("lqr", "mpc", "empc")
    assert is_robustness_case(sc)
    assert not is_robustness_case(nominal_variant(sc))
    assert not is_robustness_case(load_scenario("paper-case4"))


def test_report_draws_the_robustness_figure(tmp_path):
    out = tmp_path / "report"
    main = write_report([short("robust-push")], out, cache_dir=tmp_path / "cache")
    md = main.read_text(encoding="utf-8")
    assert "robust-push-robustness.png" in md
    with Image.open(out / "robust-push-robustness.png") as im:
        assert im.size[0] > 1000 and im.size[1] > 1000
    # the estimate's errors are in the case's metrics table
    assert "estimate_rms_error_theta1_deg" in md
