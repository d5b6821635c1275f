"""A stage's metrics lines are types (logs/lines.py, and the header of records/parts.py):
what a run writes reads back as its kind's type and writes again to the same bytes, and a
line whose fields are not its kind's is named, field and all, where it is read as one."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from taco_bench.logs.lines import (
    ContinuedLine,
    EvalLine,
    Evaluation,
    MethodLine,
    TrainLine,
)
from taco_bench.logs.metrics_file import MetricsLineError, MetricsLog, read_lines, read_metrics
from taco_bench.records.parts import StageHeader

TYPES = {line_type.kind: line_type
         for line_type in (StageHeader, EvalLine, TrainLine, ContinuedLine)}
METHODS_OWN = {"task_groups"}  # TaCo-online's: open by nature, written as MethodLine


def rewritten(path: Path, out: Path) -> tuple[bytes, dict[str, int]]:
    """``path``'s lines read as their types and written again by MetricsLog; the count of
    each kind."""
    log, counts = MetricsLog(out), {}
    for number, data in enumerate(read_metrics(path), 1):
        kind = data["kind"]
        counts[kind] = counts.get(kind, 0) + 1
        if kind in METHODS_OWN:
            record = {k: v for k, v in data.items() if k not in ("kind", "env_steps")}
            log.write(MethodLine(kind, data["env_steps"], record))
        else:
            log.write(TYPES[kind].from_json(data, f"{path}:{number}"))
    log.close()
    return out.read_bytes(), counts


def test_every_line_a_smoke_run_writes_reads_as_its_type_and_writes_back_the_same_bytes(
        smoke_runs, tmp_path):
    smoke_runs.get("taco", "transfer-mt10")  # its MTRL source run and targets, trained
    files = sorted(smoke_runs.out.rglob("metrics.jsonl"))
    assert files
    seen: dict[str, int] = {}
    for i, path in enumerate(files):
        again, counts = rewritten(path, tmp_path / f"{i}.jsonl")
        assert again == path.read_bytes(), path
        for kind, count in counts.items():
            seen[kind] = seen.get(kind, 0) + count
    assert {"header", "eval", "train"} <= set(seen), seen


def test_an_eval_line_is_an_evaluation_with_its_time_first():
    point = Evaluation(env_steps=400, updates=3, success={"reach": 1.0}, mean_success=1.0,
                       returns={"reach": 12.5})
    line = EvalLine.of(point, wall_time=2.0)
    assert list(line.fields()) == ["wall_time", "env_steps", "updates", "success",
                                   "mean_success", "returns"]
    assert point.to_json() == {k: v for k, v in line.fields().items() if k != "wall_time"}
    # a checkpoint written before returns were kept holds points without them
    old = Evaluation.from_json({"env_steps": 0, "updates": 0, "success": {"reach": 0.0},
                                "mean_success": 0.0})
    assert dict(old.returns) == {}


def test_a_train_lines_diagnostics_ride_beside_its_fields_and_may_not_replace_one():
    fields = dict(env_steps=8, updates=2, wall_time=1.0, env_steps_per_s=8.0,
                  updates_per_s=2.0, losses={"actor": 0.5}, temperature={"reach": 0.1},
                  train_success={"reach": math.nan}, train_return={"reach": math.nan},
                  train_mean_success=math.nan, train_mean_return=math.nan,
                  seconds={"update": 0.5})
    line = TrainLine(**fields, diagnostics={"w_norm": 1.5})
    assert line.fields()["w_norm"] == 1.5 and "diagnostics" not in line.fields()
    again = TrainLine.from_json(json.loads(json.dumps({"kind": "train", **line.fields()})),
                                "a line")
    assert dict(again.diagnostics) == {"w_norm": 1.5}
    assert again.train_success["reach"] is not None  # NaN until the file makes it null
    with pytest.raises(ValueError, match="may not name a train line's own fields: losses"):
        TrainLine(**fields, diagnostics={"losses": 0.0}).fields()


def test_a_line_not_of_its_kinds_fields_is_named_where_it_is_read_as_its_kind(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"kind": "eval", "wall_time": 0.0, "env_steps": 0, "updates": 0, '
                    '"success": {"reach": 0.0}, "mean_success": 0.0}\n'
                    '{"kind": "eval", "wall_time": 1.0, "env_steps": 8, "updates": 1, '
                    '"success": "high", "mean_success": 1.0}\n')
    with pytest.raises(MetricsLineError,
                       match=rf"{path}:2: success: expected dict, got str \(a 'eval' line\).*"
                             r"--restart"):
        read_lines(path, EvalLine)
    assert len(read_metrics(path)) == 2  # taken whole (sinks, export), it is JSON still
    assert read_lines(path, ContinuedLine) == []
