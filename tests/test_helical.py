"""The second model (helical swimmer, 3 states, 7 inputs) through the generic machinery."""

import magpylib as mp
import numpy as np
import pytest

import workbench as wb
from workbench.model import velocity_field
from workbench.observability import observability_map


@pytest.fixture(scope="module")
def model():
    return wb.load_model("helical")


def test_shapes_and_names(model):
    assert (model.n_x, model.n_u, model.n_y) == (3, 7, 27)
    assert [s.name for s in model.scenario] == ["azimuth", "elevation", "phase"]
    assert model.input_names[-1] == "f_rot"
    assert model.sensor_positions.shape == (9, 3)


def test_field_matches_magpylib(model):
    rng = np.random.default_rng(0)
    th = model.theta_nominal
    for _ in range(10):
        x = np.array([*rng.uniform(-0.02, 0.02, 2), rng.uniform(0.14, 0.16)])
        u = np.array(model.U(x, rng.uniform(-1, 1, 3), th)).ravel()
        B = mp.misc.Dipole(position=(0, 0, 0), moment=u[:3]).getB(x)
        m = th[model.parameter_index("m_s")] * B / np.linalg.norm(B)
        ref = mp.misc.Dipole(position=x, moment=m).getB(model.sensor_positions).ravel()
        np.testing.assert_allclose(np.array(model.h(x, u, th)).ravel(), ref, rtol=1e-9, atol=0)


def test_propulsion_along_the_commanded_direction(model):
    """With no magnetic force and no net weight the swimmer moves kappa*f along omega_hat."""
    th = model.theta_vector(m_s=1e-12, rho_s=970.0)
    x = np.array([0.01, -0.005, 0.15])
    for az, el in [(0.0, 0.0), (1.0, 0.3), (-2.0, -0.4)]:
        d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        u = np.array(model.U(x, [az, el, 0.7], th)).ravel()
        v = np.array(model.f(x, u, th)).ravel()
        np.testing.assert_allclose(v, 2e-3 * 2.0 * d, rtol=1e-9, atol=1e-9 * 4e-3)


def test_generic_stages_run_on_a_3d_model(model):
    X, Y, V = velocity_field(model, [0.0, 0.0, 0.0], n=5)
    assert V.shape == (3, 5, 5) and np.all(np.isfinite(V))
    omap = observability_map(model, grid=7)
    assert not omap.unobservable_any.any()
    assert np.all(np.isfinite(omap.condition_mean))
