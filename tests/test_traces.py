"""Traces as data (issue 29): ``workbench simulate --out D`` writes ``D/traces.parquet``,
:func:`workbench.traces.read_traces` reads it back, and every metric in ``D/metrics.json``
can be recomputed from it.

The recomputation below is written here from the definitions in docs/simulation.md
("Metrics"), not with the library's metric functions. Runs are short (3 s, 2 seeds).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import workbench as wb
from workbench import simulation as sim
from workbench import traces as tr
from workbench.cli import main
from workbench.errors import ParameterError
from workbench.report import simulation as rsm

DURATION, SEEDS = 3.0, 2


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A short CLI run with a 2 mT sensor range, so that some readings are masked."""
    d = tmp_path_factory.mktemp("traces") / "run"
    rc = main(["simulate", "--duration", f"{DURATION:g}", "--seeds", str(SEEDS),
               "--saturation", "2", "--trace-rows", "0", "--no-plots", "--quiet",
               "--out", str(d)])
    assert rc in (0, 1)
    return d


def _trailing_mean_converged_at(en: np.ndarray, w: int, thr: float) -> int:
    """First k such that the mean of en over the trailing window ending at every sample
    j >= k (the window en[max(0, j-w+1) : j+1]) is below thr; len(en) if none."""
    K = len(en)
    k = 0
    for j in range(K):
        if en[max(0, j - w + 1):j + 1].mean() >= thr:
            k = j + 1
    return k


def _metrics_from_traces(t: tr.Traces, name: str, seed: int, states: list[str],
                         opts: dict, rate: float) -> dict:
    m = t.columns["seed"] == seed
    x = np.stack([t.columns[f"true.{s}"][m] for s in states], axis=1)
    xh = np.stack([t.columns[f"{name}.{s}"][m] for s in states], axis=1)
    e = x - xh
    en = np.sqrt((e ** 2).sum(axis=1))
    K = len(en)
    k0 = int(round(opts["steady_from"] * K))
    w = max(int(round(opts["window_s"] * rate)), 1)
    k = _trailing_mean_converged_at(en, w, opts["threshold_m"])
    converged = k < K and K - k >= opts["min_hold_fraction"] * K
    return {"mae_mm": en.mean() * 1e3,
            "mae_xy_mm": list(np.abs(e).mean(axis=0) * 1e3),
            "std_xy_mm": list(e.std(axis=0) * 1e3),
            "ss_mae_mm": en[k0:].mean() * 1e3,
            "convergence_s": k / rate if converged else None,
            "converged": converged,
            "max_error_mm": en.max() * 1e3,
            "final_error_mm": en[-1] * 1e3,
            "final_window_error_mm": en[-min(w, K):].mean() * 1e3}


def test_every_metric_recomputed_from_the_traces(run_dir):
    """Done-when of issue 29: MAE, per-axis MAE and std, steady-state MAE (second half),
    convergence time, max/final errors, per seed and their means over seeds, to rounding."""
    metrics = json.loads((run_dir / "metrics.json").read_text())
    t = tr.read_traces(run_dir / tr.FILE)
    cfg = metrics["config"]
    assert t.metadata["decimation"]["every"] == 1
    assert t.metadata["samples_per_seed"] == len(t.columns["time_s"]) // SEEDS
    rate = t.metadata["sensing_rate_hz"]
    assert rate == cfg["sensing_rate_hz"]
    assert np.allclose(np.diff(t.time(cfg["seeds"][0])), 1 / rate)
    states = [s["name"] for s in cfg["states"]]
    assert sorted(metrics["estimators"]) == sorted(t.metadata["estimators"])
    checked = 0
    for name, est in metrics["estimators"].items():
        ours = []
        for row in est["per_seed"]:
            got = _metrics_from_traces(t, name, row["seed"], states, cfg["metric_options"],
                                       rate)
            ours.append(got)
            for key, value in got.items():
                if value is None or isinstance(value, bool):
                    assert row[key] == value, (name, row["seed"], key)
                else:
                    assert row[key] == pytest.approx(value, rel=1e-9, abs=1e-12), \
                        (name, row["seed"], key)
                checked += 1
        for key in ("mae_mm", "ss_mae_mm", "max_error_mm"):
            assert est["aggregate"][key]["mean"] == pytest.approx(
                np.mean([o[key] for o in ours]), rel=1e-9)
        conv = [o["convergence_s"] for o in ours if o["convergence_s"] is not None]
        mean = est["aggregate"]["convergence_s"]["mean"]
        assert (mean is None) if not conv else mean == pytest.approx(np.mean(conv), rel=1e-9)
    assert checked == 9 * SEEDS * len(metrics["estimators"])


def test_validity_columns_match_the_saturation_counts(run_dir):
    """valid.<output> is False exactly where a reading was masked: the per-output and
    per-sensor counts of metrics.json (the most in any seed) follow from the columns."""
    sat = json.loads((run_dir / "metrics.json").read_text())["saturation"]
    t = tr.read_traces(run_dir / tr.FILE)
    outputs = t.metadata["groups"]["valid"]
    per_output = {o: max(int((~t.columns[f"valid.{o}"][t.rows(s)]).sum()) for s in t.seeds)
                  for o in outputs}
    assert {o: n for o, n in per_output.items() if n} == sat["masked_samples_per_output"]
    assert sum(per_output.values()) > 0   # the 2 mT range masks some readings
    V = np.stack([t.columns[f"valid.{o}"] for o in outputs], axis=1)
    assert np.array_equal(t.columns["n_valid"], V.sum(axis=1))
    assert t.columns["valid." + outputs[0]].dtype == bool


def test_schema_units_and_metadata(run_dir):
    """Typed columns, the SI unit of each in its field metadata, and the schema version."""
    schema = pq.read_schema(run_dir / tr.FILE)
    meta = json.loads(schema.metadata[b"workbench"])
    assert (meta["schema"], meta["version"]) == (tr.SCHEMA, tr.SCHEMA_VERSION)
    assert schema.field("time_s").type == pa.float64()
    assert schema.field("seed").type == pa.int64()
    assert schema.field("time_s").metadata[b"unit"] == b"s"
    cfg = json.loads((run_dir / "metrics.json").read_text())["config"]
    for s in cfg["states"]:
        for group in ("true", "reference", *meta["estimators"]):
            assert schema.field(f"{group}.{s['name']}").metadata[b"unit"] == s["unit"].encode()
    for u in cfg["inputs"]:
        assert schema.field(f"input.{u['name']}").metadata[b"unit"] == u["unit"].encode()
    assert meta["groups"]["valid"] == cfg["model"]["outputs"]


def _synthetic(K: int, seeds: list[int]) -> tr.Traces:
    n = len(seeds)
    cols = {"time_s": np.tile(np.arange(K) / 100.0, n),
            "seed": np.repeat(np.asarray(seeds, np.int64), K),
            "true.a": np.arange(n * K, dtype=float)}
    meta = {"schema": tr.SCHEMA, "version": tr.SCHEMA_VERSION, "groups": {"true": ["a"]},
            "estimators": [], "seeds": seeds, "sensing_rate_hz": 100.0,
            "samples_per_seed": K, "decimation": {"every": 1, "max_rows": None}}
    return tr.Traces(cols, {"time_s": "s", "seed": "", "true.a": "m"}, meta)


@pytest.mark.parametrize("max_rows", [None, 1000, 999, 100, 7, 2])
def test_decimation_keeps_every_kth_sample_of_each_seed(tmp_path, max_rows):
    """At most max_rows rows, every k-th sample of each seed from its first, k recorded."""
    K, seeds = 500, [3, 4]
    path = tr.write_traces(_synthetic(K, seeds), tmp_path / "t.parquet", max_rows=max_rows)
    back = tr.read_traces(path)
    k = back.metadata["decimation"]["every"]
    rows = len(back.columns["time_s"])
    if max_rows is None or max_rows >= K * len(seeds):
        assert (k, rows) == (1, K * len(seeds))
    else:
        assert rows <= max_rows and k > 1
        assert len(seeds) * math.ceil(K / (k - 1)) > max_rows   # k is the smallest step
    for i, s in enumerate(seeds):
        idx = np.arange(0, K, k)
        assert np.array_equal(back.time(s), idx / 100.0)
        assert np.array_equal(back.series("true", s)[:, 0], i * K + idx)


def test_another_schema_version_is_one_line(tmp_path):
    """A file of another version, without workbench metadata, or not Parquet at all: one
    ParameterError line saying what was found."""
    table = pa.table({"time_s": [0.0]})
    p2 = tmp_path / "v2.parquet"
    pq.write_table(table.replace_schema_metadata(
        {b"workbench": json.dumps({"schema": tr.SCHEMA, "version": 2}).encode()}), p2)
    with pytest.raises(ParameterError, match="version 2") as e:
        tr.read_traces(p2)
    assert "\n" not in str(e.value) and f"version {tr.SCHEMA_VERSION}" in str(e.value)
    bare = tmp_path / "bare.parquet"
    pq.write_table(table, bare)
    with pytest.raises(ParameterError, match="no workbench metadata"):
        tr.read_traces(bare)
    junk = tmp_path / "junk.parquet"
    junk.write_text("not parquet")
    with pytest.raises(ParameterError, match="a Parquet file"):
        tr.read_traces(junk)
    with pytest.raises(ParameterError, match="max_rows"):
        tr.write_traces(_synthetic(3, [0]), tmp_path / "x.parquet", max_rows=0)


def test_trace_rows_only_with_run(tmp_path, capsys):
    assert main(["simulate", "roa", "--trace-rows", "10", "--out", str(tmp_path / "r")]) == 2
    assert "--trace-rows" in capsys.readouterr().err


def test_figures_drawn_from_the_written_table(tmp_path):
    """save() writes the table the figures use: the figures drawn from the file read back
    have the same lines as those drawn from the result, and the file holds the result's
    arrays exactly (on models/coils: no rotating magnet, no phase)."""
    model = wb.load_model("coils")
    res = sim.run(model, options=sim.SimulationOptions(duration_s=1.0, seeds=1,
                                                       estimators=("observer", "ekf")))
    rsm.save(res, tmp_path, figures=False)
    back = tr.read_traces(tmp_path / tr.FILE)
    seed = res.seeds[0]
    assert np.array_equal(back.series("true", seed), res.plant.x)
    assert np.array_equal(back.series("reference", seed), res.plant.xbar)
    assert np.array_equal(back.series("input", seed), res.plant.u_obs)
    for name, X in res.estimates.items():
        assert np.array_equal(back.series(name, seed), X[0])
    assert np.array_equal(back.series("valid", seed), res.valid[0])
    assert back.metadata["groups"]["input"] == [s.name for s in model.inputs]
    # a result that recorded no mask gets no mask columns (rather than an invented one)
    bare = tr.from_simulation(dataclasses.replace(res, valid=()))
    assert "valid" not in bare.metadata["groups"] and "n_valid" not in bare.columns
    for plot in (rsm.plot_paths, rsm.plot_errors):
        a, b = plot(res), plot(res, traces=back)
        for ax_a, ax_b in zip(a.axes, b.axes, strict=True):
            la, lb = ax_a.get_lines(), ax_b.get_lines()
            assert len(la) == len(lb) > 0
            for p, q in zip(la, lb, strict=True):
                assert np.array_equal(p.get_xydata(), q.get_xydata(), equal_nan=True)
