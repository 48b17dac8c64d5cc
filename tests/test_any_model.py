"""Any magnetic system (issue #15): the stages follow what a model declares, not the
milli-roller's layout: sampling by coordinate role, the model's sensor and loop facts, its
actuation law, the plant leaving the workspace, labels from the model's signals."""

from dataclasses import replace

import numpy as np
import pytest

import workbench as wb
from workbench.io import read_toml
from workbench.model import Signal, build_model, validate_config
from workbench.observability import ObservabilityOptions, observability_map
from workbench.sampling import default_inputs, default_sample_counts


def _rebuild(d, **params):
    """Build ``d`` from its own params.toml with ``params`` overriding (no check)."""
    raw = read_toml(d.params_file, "params")
    values, structure, workspace, noise, u_nominal = validate_config(d, raw, {})
    values = {**values, **params}
    return build_model(d, values, structure, workspace, noise, u_nominal)


# --------------------------------------------------------------------------- item 1
def test_default_counts_follow_roles_not_positions():
    assert default_sample_counts(wb.load_model("milliroller")) == {"heading": 4, "phase": 8}
    assert default_sample_counts(wb.load_model("helical")) == {
        "azimuth": 4, "elevation": 4, "phase": 8}
    # no phase: the heading is what turns the input, 8 headings (45 degree steps)
    assert default_sample_counts(wb.load_model("coils")) == {"heading": 8}


@pytest.mark.parametrize("role", ["phase", None])
def test_dummy_constant_coordinate_is_sampled_once(role):
    """The issue's workaround: a dummy coordinate the law ignores, placed last. It must not
    take 8 samples nor push the heading down to 4 (the 45 degree headings were then never
    sampled and N_c worst read 3.03 instead of 80.2)."""
    coils = wb.load_model("coils")
    d = coils.definition
    ff = d.feedforward
    dummy = replace(d, scenario=(*d.scenario, Signal("phase", "rad", "dummy", role=role)),
                    feedforward=lambda ops, x, r, th: ff(ops, x, r, th))
    m = _rebuild(dummy)
    assert default_sample_counts(m) == {"heading": 8, "phase": 1}
    a, b = default_inputs(coils), default_inputs(m)
    assert a.n_samples == b.n_samples == 8
    np.testing.assert_allclose(b.r[:, 0], a.r[:, 0])
    assert np.isclose(b.r[:, 0], np.pi / 4).any()  # the 45 degree heading is there
    opts = ObservabilityOptions(grid=7, scaling="noise")
    ma = observability_map(coils, grid=7, inputs=opts.input_set(coils), scaling="noise")
    mb = observability_map(m, grid=7, inputs=opts.input_set(m), scaling="noise")
    np.testing.assert_allclose(mb.condition_worst, ma.condition_worst, rtol=1e-9)
