"""The record types: real records read and written byte for byte, validation by field and
reason, and what each kind answers in place of its consumers' old branches."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from taco_bench.cards.schema import to_plain
from taco_bench.records.types import (
    EvalPoint,
    MtrlRecord,
    Record,
    ResultError,
    TransferRecord,
    as_record,
    load_record,
    record_type,
    success_auc,
    write_record,
)
from taco_bench.store.run_files import MTRL_STAGE

REPO = Path(__file__).resolve().parent.parent
# Two real smoke records (paco on mtrl-mt10 and on transfer-3to1, as a run wrote them),
# and whatever results/ holds: every record on disk must read and write back unchanged.
DATA = Path(__file__).resolve().parent / "data" / "records"
ON_DISK = sorted([*DATA.glob("*.json"), *(REPO / "results").glob("*/*/seed-*.json")])


def _json(name: str) -> dict:
    return json.loads((DATA / name).read_text())


@pytest.mark.parametrize("path", ON_DISK, ids=lambda p: p.name)
def test_a_record_on_disk_reads_and_writes_back_byte_for_byte(path, tmp_path):
    text = path.read_text()
    record = load_record(path)
    assert record.to_json() == json.loads(text)
    assert record.dumps() == text
    write_record(tmp_path / "again.json", record)
    assert (tmp_path / "again.json").read_text() == text
    assert Record.from_json(json.loads(text)).dumps() == text


def test_every_record_a_smoke_run_writes_reads_back_to_the_same_bytes(smoke_runs):
    """The records a run writes now (an MTRL run, a transfer and the SAC-scratch baseline
    it runs first, and any others this session's smoke runs left), not only the two kept
    in tests/data: each reads back as its type and writes the same bytes again."""
    smoke_runs.get("random", "mtrl-mt10")
    smoke_runs.get("random", "transfer-3to1")
    paths = sorted(smoke_runs.out.rglob("result.json"))
    kinds = set()
    for path in paths:
        record = load_record(path)
        assert record.dumps() == path.read_text(), path
        kinds.add(record.KIND)
    assert len(paths) >= 3 and kinds == {"mtrl", "transfer"}


def test_a_key_a_record_leaves_out_stays_out_and_a_null_stays_null():
    """SAC-scratch's own transfer record has no scratch and no cost keys; another
    method's has both, a cost null where it is undefined; a version-2 record has no
    snapshots. Written again, each is as it was (the JSON of the runs before the types)."""
    data = _json("transfer-3to1-paco.json")
    own = copy.deepcopy(data)
    for target in own["targets"]:
        for key in ("scratch", "transfer_cost", "relative_transfer_cost"):
            del target[key]
    assert Record.from_json(own).to_json() == own
    assert data["targets"][0]["transfer_cost"] is None  # a null kept as null
    assert Record.from_json(data).to_json() == data
    older = _json("mtrl-mt10-paco.json")
    older["schema_version"] = 2
    del older["evidence"]["final"]["snapshots"], older["execution"]
    assert Record.from_json(older).to_json() == older


def test_the_kind_picks_the_type_and_to_json_is_a_copy():
    mtrl, transfer = _json("mtrl-mt10-paco.json"), _json("transfer-3to1-paco.json")
    assert type(Record.from_json(mtrl)) is MtrlRecord
    assert type(Record.from_json(transfer)) is TransferRecord
    assert record_type("transfer") is TransferRecord
    record = as_record(mtrl)
    record.to_json()["seed"] = 99  # the record stays as read
    assert record.seed == 0 and mtrl["seed"] == 0
    with pytest.raises(ResultError, match="kind: expected 'mtrl', got 'transfer'"):
        MtrlRecord.from_json(transfer)
    with pytest.raises(ResultError, match="kind: expected 'mtrl' or 'transfer', got 'x'"):
        as_record({"kind": "x"})


@pytest.mark.parametrize(("name", "edit", "field", "reason"), [
    ("mtrl-mt10-paco.json", lambda r: r.update(kind="both"), "kind",
     "expected 'mtrl' or 'transfer', got 'both'"),
    ("mtrl-mt10-paco.json", lambda r: r["metrics"].update(success={}), "metrics.success",
     "no tasks"),
    ("mtrl-mt10-paco.json", lambda r: r.pop("env"), "env", "missing"),
    ("mtrl-mt10-paco.json", lambda r: r["curve"][1].update(env_steps=-1),
     "curve[1].env_steps", "evaluations must be in order"),
    ("mtrl-mt10-paco.json", lambda r: r["evidence"]["final"].update(policy="md5:0"),
     "evidence.final.policy", "expected sha256:<64 hex digits> or null"),
    ("transfer-3to1-paco.json", lambda r: r.update(targets=[]), "targets", "no targets"),
    ("transfer-3to1-paco.json", lambda r: r["targets"][1].update(n=3),
     "targets[1].n", "n must be null when not reached"),
    ("transfer-3to1-paco.json", lambda r: r["targets"][0].update(final_success=2),
     "targets[0].final_success", "a success rate must be in [0, 1], got 2"),
])
def test_validation_names_the_field_and_the_reason(name, edit, field, reason):
    record = _json(name)
    edit(record)
    with pytest.raises(ResultError) as info:
        Record.from_json(record, "r.json")
    assert (info.value.source, info.value.field, info.value.reason) == ("r.json", field, reason)
    with pytest.raises(ResultError, match=re.escape("(top): a result record is a JSON object")):
        Record.from_json([record])


def test_an_unreadable_file_is_a_result_error(tmp_path):
    with pytest.raises(ResultError, match="cannot be read"):
        load_record(tmp_path / "missing.json")


def test_an_mtrl_record_has_one_stage_and_scores_per_task():
    data = _json("mtrl-mt10-paco.json")
    record = as_record(data)
    assert list(record.stages()) == [MTRL_STAGE] and record.targets == ()
    assert to_plain(record.stage_curves()) == {MTRL_STAGE: data["curve"]}
    assert record.scores() == data["metrics"]["success"]
    setup = record.stage_env(MTRL_STAGE)
    assert setup.tasks == setup.agent_tasks == tuple(data["env"]["tasks"]) and setup.kwargs == {}
    (run,) = record.multitask_runs(Path("runs/x"))
    assert (run.folder, run.tasks, run.name) == (Path("runs/x"), setup.tasks, "mtrl-mt10")


def test_a_transfer_record_has_a_stage_and_a_score_per_target():
    data = _json("transfer-3to1-paco.json")
    record = as_record(data)
    tasks = [target["task"] for target in data["targets"]]
    assert list(record.stages()) == tasks == [target.task for target in record.targets]
    assert record.scores() == {t["task"]: t["final_success"] for t in data["targets"]}
    first = data["targets"][0]
    setup = record.stage_env(first["task"])
    assert setup.tasks == (first["task"],) and setup.kwargs == first["env"]["kwargs"]
    assert setup.agent_tasks == (*first["source_run"]["tasks"], first["task"])
    runs = record.multitask_runs(Path("runs/x"))  # each target's source, not the run itself
    assert [run.folder for run in runs] == [Path(t["source_run"]["dir"]) for t in data["targets"]]
    assert runs[0].name == f"source {first['source_run']['task_set']}"


def test_a_target_from_scratch_is_evaluated_on_its_task_alone():
    data = copy.deepcopy(_json("transfer-3to1-paco.json"))
    data["targets"][0]["source_run"] = None
    record = as_record(data)
    task = data["targets"][0]["task"]
    assert record.stage_env(task).agent_tasks == (task,)
    assert len(record.multitask_runs(Path("."))) == len(data["targets"]) - 1


# -- a metric derived from the curves: the area under the success curve --------------------
CURVE = [{"env_steps": 0, "success": {"a": 0.0, "b": 0.0}},
         {"env_steps": 100, "success": {"a": 1.0, "b": 0.0}},  # mean 0.5
         {"env_steps": 300, "success": {"a": 1.0, "b": 1.0}}]  # mean 1


def _points(curve: list[dict]) -> tuple[EvalPoint, ...]:
    return tuple(EvalPoint(**point) for point in curve)


def test_the_area_under_a_hand_made_success_curve():
    # trapezoids 100 * (0 + 0.5) / 2 + 200 * (0.5 + 1) / 2 = 175, over the 300 steps spanned
    assert success_auc(_points(CURVE)) == pytest.approx(175 / 300)
    assert success_auc(_points(CURVE[1:])) == pytest.approx(0.75)  # from 100 to 300 env steps
    assert success_auc(_points([{"env_steps": 0, "success": {"a": 0.4}}])) == 0.4  # once
    mtrl = copy.deepcopy(_json("mtrl-mt10-paco.json"))
    mtrl["curve"] = CURVE
    assert as_record(mtrl).success_auc() == pytest.approx(175 / 300)


def test_a_transfer_records_area_is_per_target_and_averaged():
    data = copy.deepcopy(_json("transfer-3to1-paco.json"))
    first, second = data["targets"]
    first["curve"] = [{"env_steps": 0, "success": {first["task"]: 0.0}},
                      {"env_steps": 200, "success": {first["task"]: 1.0}}]
    # a finetune that stopped at the threshold: its span is its own
    second["curve"] = [{"env_steps": 0, "success": {second["task"]: 1.0}},
                       {"env_steps": 100, "success": {second["task"]: 1.0}}]
    record = as_record(data)
    stages = record.stages()
    assert stages[first["task"]].success_auc == pytest.approx(0.5)
    assert stages[second["task"]].success_auc == pytest.approx(1.0)
    assert record.success_auc() == pytest.approx(0.75)
