"""The time series of a simulation as a table: ``traces.parquet``, written and read back.

One row per (seed, sensing instant), one typed column per signal (Parquet through pyarrow:
columnar, typed, compressed, and read as it is by pandas, polars, MATLAB's ``parquetread``
or DuckDB). docs/simulation.md, "Output", states the layout:

``time_s`` (float64, s), ``seed`` (int64), ``true.<state>`` (the plant's state),
``<estimator>.<state>`` (each estimator's estimate), ``reference.<state>`` (the reference
state x̄ in force), ``input.<input>`` (the estimators' input ū in force),
``valid.<output>`` (bool: the estimators used that output at that sample; False: masked
as saturated) and ``n_valid`` (int64, the count of valid outputs). Each column's SI unit is
its field's ``unit`` metadata; the file's ``workbench`` metadata (JSON) holds the schema
name and version, the groups and their names, the seeds, the sensing rate and the
decimation.

:func:`from_simulation` builds the full-rate table of a
:class:`~workbench.simulation.SimulationResult` (the figures are drawn from it),
:func:`write_traces` writes it (decimated to at most ``max_rows`` rows, every k-th sample)
and :func:`read_traces` reads a file back into a :class:`Traces`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ParameterError, received
from .io import write_atomic

__all__ = ["DEFAULT_MAX_ROWS", "FILE", "SCHEMA", "SCHEMA_VERSION", "Traces", "decimation_step",
           "from_simulation", "read_traces", "write_traces"]

#: The file name in an output directory.
FILE = "traces.parquet"
#: Schema name and version, in the file's ``workbench`` metadata; :func:`read_traces`
#: refuses another.
SCHEMA = "workbench.traces"
SCHEMA_VERSION = 1
#: Default most rows written (over all seeds): every sample up to this many, else every
#: k-th (:func:`decimation_step`). The default run (60 s at 0.94 kHz, 5 seeds: 282 000
#: samples) is written every 3rd sample: 94 000 rows, 8.7 MB (docs/simulation.md, "Traces").
DEFAULT_MAX_ROWS = 100_000
_META = b"workbench"


@dataclass(frozen=True)
class Traces:
    """A trace table: numpy arrays per column, their units and the file's metadata.

    Attributes
    ----------
    columns : dict str -> ndarray, shape (rows,)
        By column name (module docstring); rows ordered by seed, then time.
    units : dict str -> str
        SI unit of each column ("1" for counts and flags, "" for the seed).
    metadata : dict
        ``schema``, ``version``, ``groups`` (group -> the names after the dot),
        ``estimators``, ``seeds``, ``sensing_rate_hz``, ``samples_per_seed`` (at full rate)
        and ``decimation`` (``every``: the step k, ``max_rows``, ``rule``).
    """

    columns: dict
    units: dict
    metadata: dict = field(default_factory=dict)

    @property
    def seeds(self) -> list[int]:
        return list(self.metadata["seeds"])

    def rows(self, seed: int) -> np.ndarray:
        """Boolean row mask of one seed."""
        return self.columns["seed"] == seed

    def time(self, seed: int | None = None) -> np.ndarray:
        """Sample instants of ``seed`` (default the first), s, shape (K,)."""
        return self.columns["time_s"][self.rows(self.seeds[0] if seed is None else seed)]

    def series(self, group: str, seed: int | None = None) -> np.ndarray:
        """The columns of ``group`` (``"true"``, an estimator, ``"reference"``, ``"input"``,
        ``"valid"``) for ``seed`` (default the first) as one array, shape (K, n), in the
        columns' units."""
        names = self.metadata["groups"].get(group)
        if names is None:
            raise ParameterError(received("trace group", group,
                                          f"one of {', '.join(self.metadata['groups'])}"))
        m = self.rows(self.seeds[0] if seed is None else seed)
        cols = [self.columns[f"{group}.{n}"][m] for n in names]
        return np.stack(cols, axis=1) if cols else np.zeros((int(m.sum()), 0))


def from_simulation(result) -> Traces:
    """The full-rate trace table of a :class:`~workbench.simulation.SimulationResult`
    (without ``valid.*`` and ``n_valid`` when the result recorded no mask,
    ``result.valid`` empty)."""
    p = result.plant
    c = result.config
    K = len(p.t)
    seeds = [int(s) for s in result.seeds]
    n = len(seeds)
    states = c.get("states") or [{"name": f"x_{i}", "unit": "m"} for i in range(p.x.shape[1])]
    inputs = c.get("inputs") or [{"name": f"u_{i}", "unit": ""}
                                 for i in range(p.u_obs.shape[1])]
    outputs = list(c["model"]["outputs"])
    cols: dict[str, np.ndarray] = {"time_s": np.tile(np.asarray(p.t, float), n),
                                   "seed": np.repeat(np.asarray(seeds, np.int64), K)}
    units = {"time_s": "s", "seed": ""}
    groups: dict[str, list[str]] = {}

    def add(group, signals, values):     # values (n_seeds, K, len(signals))
        groups[group] = [s["name"] for s in signals]
        for i, s in enumerate(signals):
            cols[f"{group}.{s['name']}"] = np.ascontiguousarray(values[:, :, i].reshape(-1))
            units[f"{group}.{s['name']}"] = s["unit"]

    add("true", states, np.broadcast_to(p.x, (n, *p.x.shape)))
    for name, X in result.estimates.items():
        add(name, states, np.asarray(X, float))
    add("reference", states, np.broadcast_to(p.xbar, (n, *p.xbar.shape)))
    add("input", inputs, np.broadcast_to(p.u_obs, (n, *p.u_obs.shape)))
    if len(result.valid):   # not recorded (a result built by hand): no mask columns
        valid = np.asarray(result.valid, bool)
        add("valid", [{"name": o, "unit": "1"} for o in outputs], valid)
        cols["n_valid"] = valid.sum(axis=2).reshape(-1).astype(np.int64)
        units["n_valid"] = "1"
    meta = {"schema": SCHEMA, "version": SCHEMA_VERSION, "groups": groups,
            "estimators": list(result.estimates), "seeds": seeds,
            "sensing_rate_hz": float(p.sensing_rate), "samples_per_seed": K,
            "model": c["model"].get("model"),
            "decimation": {"every": 1, "max_rows": None, "rule": "full rate"}}
    return Traces(cols, units, meta)


def decimation_step(samples: int, seeds: int, max_rows: int | None) -> int:
    """The step k of the decimation of ``seeds`` runs of ``samples`` samples: 1 (every
    sample) when seeds · samples ≤ ``max_rows`` (or ``max_rows`` is None), else the
    smallest k with seeds · ⌈samples / k⌉ ≤ max_rows (at most ``samples``: one row per
    seed is always kept)."""
    if max_rows is None or seeds * samples <= max_rows:
        return 1
    k = math.ceil(seeds * samples / max_rows)
    while k < samples and seeds * math.ceil(samples / k) > max_rows:
        k += 1
    return min(k, max(samples, 1))


def _decimated(traces: Traces, max_rows: int | None) -> Traces:
    """Every k-th sample of every seed (sample 0 kept), k = :func:`decimation_step`."""
    K = traces.metadata["samples_per_seed"]
    k = decimation_step(K, len(traces.seeds), max_rows)
    rule = ("every sample (at most max_rows rows)" if k == 1 else
            f"every k-th sample of each seed from the first, k = {k} (more than max_rows "
            "rows at full rate); metrics.json is computed at full rate")
    meta = {**traces.metadata, "decimation": {"every": k, "max_rows": max_rows, "rule": rule}}
    if k == 1:
        return Traces(traces.columns, traces.units, meta)
    keep = (np.arange(len(traces.columns["time_s"])) % K) % k == 0
    return Traces({n: v[keep] for n, v in traces.columns.items()}, traces.units, meta)


def write_traces(traces: Traces, path, *, max_rows: int | None = DEFAULT_MAX_ROWS) -> Path:
    """Write ``traces`` as Parquet (zstd), decimated to at most ``max_rows`` rows.

    Parameters
    ----------
    traces : Traces
        Full rate (:func:`from_simulation`).
    path : path
        The file, written atomically.
    max_rows : int or None
        Most rows over all seeds (None: every sample); see :func:`decimation_step`.

    Returns
    -------
    Path
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    if max_rows is not None and (isinstance(max_rows, bool) or not isinstance(max_rows, int)
                                 or max_rows < 1):
        raise ParameterError(received("max_rows", max_rows, "a row count >= 1 or None"))
    t = _decimated(traces, max_rows)
    fields, arrays = [], []
    for name, v in t.columns.items():
        a = pa.array(v)
        fields.append(pa.field(name, a.type, metadata={b"unit": t.units[name].encode()}))
        arrays.append(a)
    table = pa.Table.from_arrays(arrays, schema=pa.schema(
        fields, metadata={_META: json.dumps(t.metadata).encode()}))
    return write_atomic(path, lambda p: pq.write_table(table, p, compression="zstd"))


def read_traces(path) -> Traces:
    """Read a ``traces.parquet`` back: numpy arrays per column, units and metadata.

    Raises
    ------
    ParameterError
        Not a readable Parquet file, or no workbench trace table of schema version
        :data:`SCHEMA_VERSION` (one line naming the version found).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = Path(path)
    try:
        table = pq.read_table(p)
    except (OSError, pa.ArrowException) as exc:
        raise ParameterError(received("traces file", str(p), f"a Parquet file ({exc})")
                             ) from None
    raw = (table.schema.metadata or {}).get(_META)
    try:
        meta = json.loads(raw) if raw is not None else {}
    except ValueError:
        meta = {}
    if meta.get("schema") != SCHEMA or meta.get("version") != SCHEMA_VERSION:
        found = (f"schema {meta.get('schema')!r} version {meta.get('version')!r}"
                 if meta else "no workbench metadata")
        raise ParameterError(received(f"traces file {p}", found,
                                      f"schema {SCHEMA!r} version {SCHEMA_VERSION}"))
    columns = {n: table.column(n).to_numpy() for n in table.column_names}
    units = {f.name: (f.metadata or {}).get(b"unit", b"").decode() for f in table.schema}
    return Traces(columns, units, meta)
