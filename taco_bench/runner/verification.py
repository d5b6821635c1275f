"""What makes a result record believable: it agrees with its protocol, with itself, with
the files that produced it, and with its policy re-evaluated.

Three levels, each a list of problems ``(field, reason)`` (empty: none):

* :func:`record_problems`: the record against its protocol card's full budget and
  against itself (the curve ends at the budget, the stage is the protocol's, every
  aggregate is recomputed from the per-task numbers, n from the curve, the costs
  from n);
* :func:`folder_problems`: the record against its run folder (the sha256 of each
  stage's metrics.jsonl and policy.pt, and the eval lines give the record's curve);
* :func:`reevaluation_problems`: each stage's final policy, loaded from its file and
  evaluated again on the protocol's evaluation goals, must give the record's final
  success. On the CPU evaluation is deterministic, so this is exact for runs made on
  the CPU; a run made on a GPU may differ by an episode where float arithmetic tips a
  success, and the message says so. Each stage's snapshots (the policies of 4 evenly
  spaced evaluation points before its end, cards.protocols.snapshot_steps) are evaluated
  again too, and must give the curve's success there exactly for a CPU run, and within
  sampling error for a GPU run (:func:`fisher_p`, against an evaluation on
  ``GPU_RECHECK_FACTOR`` times as many goals the run never evaluated on), so that a
  curve has to come from policies that had it.

None of them proves the training budget: the policies could have been trained longer,
or otherwise, than the record says. Only training again can show that.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

from taco_bench.cards.protocols import FULL_BUDGET, METAWORLD_NUM_GOALS, ProtocolCard
from taco_bench.cards.schema import to_plain
from taco_bench.records.evidence_files import file_sha256, record_snapshot_steps
from taco_bench.records.types import STAGE_FILES, Problem, Record, RecordLike, as_record
from taco_bench.store.reading import InputFileError
from taco_bench.store.run_files import (
    metrics_file_name,
    snapshot_file,
    snapshot_file_name,
    stage_folder,
)


def _learns(record: Record) -> bool:
    """Whether the record's method trains (one that does not is evaluated once, at 0)."""
    from taco_bench.cards.files import UnknownNameError
    from taco_bench.methods.registry import get_method

    try:
        return get_method(record.method_name).load().learns
    except UnknownNameError:
        return True  # not installed: submit reports that on its own


def record_problems(record: RecordLike, protocol: ProtocolCard,
                    budget: str = FULL_BUDGET) -> list[Problem]:
    """The record against its protocol's ``budget`` (a submission's: full), and against
    itself (what its kind must satisfy:
    :meth:`taco_bench.records.types.Record.protocol_problems`)."""
    record = as_record(record)
    version = record.protocol.version
    if version != protocol.version:  # a hash of the card as it is, beside another version
        return [("protocol.version", f"is {version}, and the {protocol.name} card it names "
                 f"by its hash is version {protocol.version} (the record was edited)")]
    if record.stage != to_plain(protocol.budget(budget).train):
        return [("stage", f"is not {protocol.name}'s {budget} stage (a smoke, an older or "
                 "an overridden budget)")]  # everything else rests on the stage
    return record.protocol_problems(protocol, budget, _learns(record))
def folder_problems(record: RecordLike, run_dir: Path) -> list[Problem]:
    """The record against the run folder it was read from: its evidence hashes (each
    stage's metrics.jsonl, policy and snapshots), and each stage's curve against the
    eval lines of its metrics.jsonl."""
    record = as_record(record)
    files = {}
    for stage, steps in record_snapshot_steps(record).items():
        folder = stage_folder(run_dir, stage)
        files[stage] = {kind: folder / name for kind, name in STAGE_FILES.items()}
        files[stage].update({f"snapshots.{step}": snapshot_file(folder, step)
                             for step in steps})
    return _evidence_problems(record, files)


def published_problems(record: RecordLike, folder: Path) -> list[Problem]:
    """The record against what its submission published in results/ (``folder``: the
    seed's folder beside its record): each stage's metrics.jsonl against its hash and
    the curve. The policies are not in results/ (nor in git); ``--verify`` checks them."""
    record = as_record(record)
    return _evidence_problems(record, {
        stage: {"metrics": Path(folder) / metrics_file_name(stage)}
        for stage in record.stage_curves()})


def _evidence_problems(record: Record, files: Mapping[str, Mapping[str, Path]]
                       ) -> list[Problem]:
    """The record's evidence against ``files`` (stage -> evidence kind -> where the file
    is: 'metrics', 'policy', 'snapshots.<env steps>'): each file there with the hash the
    evidence names; the evidence names the record's stages and snapshot points; each
    metrics file's header is the record's run and its eval lines are the curve."""
    from taco_bench.logs.lines import EvalLine
    from taco_bench.logs.metrics_file import MetricsFileError, read_lines

    evidence, version = record.evidence, record.schema_version
    if version < 2 or evidence is None:
        return [("evidence", f"missing: a record of schema {version} holds "
                 "no hashes of its files; rerun with this taco-bench")]
    if version < 3:
        return [("evidence", f"a record of schema {version} keeps no "
                 "snapshot policies, so its curve cannot be re-evaluated; rerun with this "
                 "taco-bench")]
    problems: list[Problem] = []
    curves = record.stage_curves()
    metrics_files = {stage: files[stage]["metrics"] for stage in curves}
    problems += _header_problems(record, metrics_files)
    if set(evidence) != set(curves):
        problems.append(("evidence", "does not name the record's stages"))
    points = record_snapshot_steps(record)
    for stage, curve in curves.items():
        named_files = evidence.get(stage)
        hashes = {} if named_files is None else {"metrics": named_files.metrics,
                                                 "policy": named_files.policy}
        named = {} if named_files is None else dict(named_files.snapshots or {})
        if sorted(named, key=int) != [str(step) for step in points[stage]]:
            problems.append((f"evidence.{stage}.snapshots", f"names the points "
                             f"{sorted(map(int, named))}; the stage keeps those at "
                             f"{points[stage]} env steps"))
        hashes.update({f"snapshots.{step}": named.get(str(step)) for step in points[stage]})
        for kind, path in files[stage].items():
            try:
                found = file_sha256(path)
            except InputFileError as err:  # a FIFO, /dev/zero, a file no run wrote
                problems.append((f"evidence.{stage}.{kind}", str(err)))
                continue
            if found is None:
                why = (" (the run kept no policy at that point: it was started by a "
                       "taco-bench before snapshots; rerun it)" if "." in kind else "")
                problems.append((f"evidence.{stage}.{kind}", f"{path} is missing{why}"))
            elif hashes.get(kind) != found:
                problems.append((f"evidence.{stage}.{kind}", f"{path} is not the file the "
                                 "record was made from (its sha256 differs)"))
        metrics = metrics_files[stage]
        if not metrics.exists():
            continue
        try:
            lines = read_lines(metrics, EvalLine)
        except MetricsFileError as err:
            problems.append((f"metrics ({stage})", str(err)))
            continue
        logged = [(line.env_steps, dict(line.success)) for line in lines]
        if logged != [(point.env_steps, dict(point.success)) for point in curve]:
            problems.append((f"curve ({stage})", "differs from the eval lines of its "
                             "metrics.jsonl"))
    return problems


def _rates(success: Mapping[str, float]) -> str:
    return ", ".join(f"{task} {rate:.2f}" for task, rate in success.items())


def _header_problems(record: Record, metrics_files: Mapping[str, Path]) -> list[Problem]:
    """Each stage's metrics header says it ran this protocol card, budget, seed and
    method card: a record copied into another seed's name does not pass."""
    from taco_bench.logs.metrics_file import MetricsFileError, MetricsLineError, read_lines
    from taco_bench.records.parts import StageHeader

    problems: list[Problem] = []
    for stage, path in metrics_files.items():
        if not path.exists():
            continue
        try:
            headers = read_lines(path, StageHeader)
        except MetricsLineError as err:
            problems.append((f"metrics ({stage})", str(err)))
            continue
        except MetricsFileError:
            continue  # not JSON lines: said once, by the curve's check
        if not headers:
            problems.append((f"metrics ({stage})", f"{path} has no header line"))
            continue
        header = headers[0]
        for key, said, ran in (
                ("seed", record.seed, header.seed), ("budget", record.budget, header.budget),
                ("protocol", record.protocol_hash, header.protocol.hash),
                ("method", record.method_hash, header.method.hash)):
            if ran != said:
                problems.append((key, f"the record says {said}, its run ({path}) was "
                                 f"{ran}"))
    return problems


def final_success(record: RecordLike) -> dict[str, Mapping[str, float]]:
    """Each stage's final per-task success, as the record states it."""
    return {name: stage.final_success for name, stage in as_record(record).stages().items()}


# --verify's test of a snapshot against the curve (SUBMITTING.md: "What a row proves")
ALPHA = 1e-3  # the most a record of an honest run is refused, shared by its snapshots
# A GPU run's snapshot is evaluated on this many times the curve's goals per task, goals
# the run never evaluated on (as many as a task has left): the curve's count is then held
# against a tighter estimate of the policy's success. 4: the claims it lets through fall
# from 38 to 34 of 50 for a policy at 20/50 (MT10), and from 9 to 5 of 10 for one at 0
# (a transfer target); all 45 goals left would gain one episode more at over twice the
# evaluations (SUBMITTING.md gives the bounds).
GPU_RECHECK_FACTOR = 4


def _log_comb(n: int, k: int) -> float:
    return math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)


def fisher_p(stated: int, found: int, episodes: int, found_episodes: int | None = None
             ) -> float:
    """Two-sided p-value of Fisher's exact test that two evaluations, of ``episodes``
    episodes with ``stated`` successes and of ``found_episodes`` (default: as many) with
    ``found``, have one success probability: the chance, under that, of a split of their
    ``stated + found`` successes at least as uneven (hypergeometric, given the total)."""
    other = episodes if found_episodes is None else found_episodes
    total = stated + found

    def log_p(x: int) -> float:  # x of the total among the first evaluation's episodes
        return (_log_comb(episodes, x) + _log_comb(other, total - x)
                - _log_comb(episodes + other, total))

    observed = log_p(stated)
    return min(1.0, sum(math.exp(log_p(x))
                        for x in range(max(0, total - other), min(total, episodes) + 1)
                        if log_p(x) <= observed + 1e-9))


def run_folder_policies(record: RecordLike, run_dir: Path
                        ) -> tuple[dict[str, Path], dict[str, dict[int, Path]]]:
    """(each stage's final policy, each stage's snapshots by env steps) in a run folder."""
    folders = {stage: stage_folder(run_dir, stage) for stage in as_record(record).stages()}
    return ({stage: folder / STAGE_FILES["policy"] for stage, folder in folders.items()},
            {stage: {step: snapshot_file(folders[stage], step) for step in steps}
             for stage, steps in record_snapshot_steps(record).items()})


def published_policies(record: RecordLike, folder: Path
                       ) -> tuple[dict[str, Path], dict[str, dict[int, Path]]]:
    """The same, in a seed's folder of a submission's policies (submit's layout)."""
    return ({stage: Path(folder) / f"{stage}.pt" for stage in as_record(record).stages()},
            {stage: {step: Path(folder) / snapshot_file_name(stage, step) for step in steps}
             for stage, steps in record_snapshot_steps(record).items()})


def reevaluation_problems(record: RecordLike, policies: Mapping[str, Path],
                          protocol: ProtocolCard,
                          snapshots: Mapping[str, Mapping[int, Path]] | None = None,
                          budget: str = FULL_BUDGET) -> list[Problem]:
    """Each stage's policy file (hash checked against the evidence), evaluated again on
    the CPU as the run evaluated it; its per-task success must be the record's. Each of
    its ``snapshots`` (env steps -> file, hash checked too), evaluated again, must give
    the curve's per-task success at that point exactly where the run was on the CPU (an
    evaluation is a function of the policy, the goals and the wave width: the same
    numbers, as for the final policy). A run on a GPU may tip an episode either way, so
    there the curve must be within the evaluation's own sampling error: Fisher's exact
    test of the two success counts (over all the stage's evaluation episodes), at ALPHA
    shared by every snapshot of the record. ``budget``: the stage
    the record ran (a submission's: full; ``submit --dry-run`` rehearses on others)."""
    import torch

    typed = as_record(record)

    from taco_bench.cards.plan import plan_budget
    from taco_bench.loop.evaluation import unseen_goals
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.agents import build_agent, task_spec
    from taco_bench.runner.stages import evaluate_agent
    from taco_bench.store.checkpoint import load_checkpoint

    plan = plan_budget(protocol, budget, get_method(typed.method_name).card()
                       ).train.for_seed(typed.seed)
    problems: list[Problem] = []
    stated = final_success(typed)
    curves = typed.stage_curves()
    snapshots = snapshots or {}
    alpha = ALPHA / max(1, sum(map(len, record_snapshot_steps(typed).values())))

    def evaluated(name: str, path: Path, unseen: bool = False):
        """The policy in ``path`` evaluated as the run evaluated stage ``name``; with
        ``unseen``, on GPU_RECHECK_FACTOR times as many goals the run never used
        (on the run's own, where its tasks have no others)."""
        setup = typed.stage_env(name)  # MTRL's task set, or a target (after its source's)
        tasks, kwargs = setup.tasks, setup.kwargs
        spec = task_spec(setup.agent_tasks)
        agent = build_agent(plan.card, spec, torch.device("cpu"), typed.seed)
        agent.load_policy_state(load_checkpoint(path)["policy"])
        stage_plan = plan.on_env(setup.role, setup.env_id, tasks, kwargs)
        goals = None
        if unseen:
            per_task = stage_plan.stage.eval_episodes_per_task
            goals = unseen_goals(len(tasks), per_task, GPU_RECHECK_FACTOR * per_task,
                                 stage_plan.seeds.eval_goals)
            goals = goals if goals.shape[1] else None
        return evaluate_agent(agent, stage_plan, "sync", torch.device("cpu"), goals=goals)

    for name, path in policies.items():
        digest = typed.evidence[name].policy
        if file_sha256(path) != digest:
            problems.append((f"evidence.{name}.policy", f"{path} is not the policy the record "
                             "was made with (its sha256 differs)"))
            continue
        result = evaluated(name, path)
        if result.per_task() != stated[name]:
            where = "" if typed.device.startswith("cpu") else (
                f" (the run was on {typed.device}: float arithmetic there may tip an "
                "episode; rerun on the CPU to compare exactly)")
            problems.append((f"success ({name})", f"the policy re-evaluated gives "
                             f"{_rates(result.per_task())}; the record says "
                             f"{_rates(stated[name])}{where}"))
        named = typed.evidence[name].snapshots or {}
        points = {point.env_steps: dict(point.success) for point in curves[name]}
        for step, snapshot in sorted(snapshots.get(name, {}).items()):
            field = f"evidence.{name}.snapshots.{step}"
            if not Path(snapshot).exists():
                problems.append((field, f"{snapshot} is missing: the policy kept at {step} "
                                 "env steps, which --verify evaluates against the curve"))
                continue
            if file_sha256(snapshot) != named.get(str(step)):
                problems.append((field, f"{snapshot} is not the policy the record was made "
                                 "with (its sha256 differs)"))
                continue
            if step not in points:
                problems.append((field, f"the curve has no evaluation at {step} env steps"))
                continue
            on_cpu = typed.device.startswith("cpu")
            result = evaluated(name, snapshot, unseen=not on_cpu)
            if on_cpu:  # deterministic: the curve's own numbers
                if result.per_task() != points[step]:
                    problems.append((f"curve ({name}) at {step} env steps", (
                        f"the curve says {_rates(points[step])}, and the policy kept there "
                        f"({snapshot}) re-evaluated gives {_rates(result.per_task())}: an "
                        "evaluation on the CPU is deterministic (the same goals, waves and "
                        "kernels as the run's), so the curve is not that policy's")))
                continue
            per_task = plan.stage.eval_episodes_per_task
            episodes = len(points[step]) * per_task
            said = round(sum(points[step].values()) * per_task)
            tried, found = result.success.size, int(result.success.sum())
            which = ("goals the run did not evaluate on" if per_task < METAWORLD_NUM_GOALS else
                     "the run's goals (its tasks have no others)")
            p = fisher_p(said, found, episodes, tried)
            if p < alpha:
                problems.append((f"curve ({name}) at {step} env steps", (
                    f"the curve says {said}/{episodes} successful evaluation episodes, and "
                    f"the policy kept there ({snapshot}), evaluated on {tried} {which}, has "
                    f"{found}/{tried}: two evaluations of one policy differ so much with "
                    f"probability {p:.1e} (Fisher's exact test; refused "
                    f"below {alpha:.1e}), so the curve is not that policy's")))
    return problems


def stage_reevaluation_problems(record: RecordLike, stage: str, policy: Path,
                                protocol: ProtocolCard, snapshots: Mapping[int, Path],
                                budget: str = FULL_BUDGET) -> list[Problem]:
    """:func:`reevaluation_problems` for one stage, with a file that cannot be evaluated
    said as a problem naming it (a corrupt file; one that does not fit the method's
    network, by tensor; an act that fails), so that the other stages and records go on."""
    from taco_bench.loop.policy import policy_error
    from taco_bench.store.checkpoint import CheckpointError, load_checkpoint

    try:
        return reevaluation_problems(record, {stage: policy}, protocol, {stage: snapshots},
                                     budget)
    except (CheckpointError, InputFileError) as err:  # the file, named, in one line
        return [(f"policy ({stage})", str(err))]
    except Exception as err:
        try:
            state = load_checkpoint(policy).get("policy")
        except (CheckpointError, AttributeError):
            state = None
        return [(f"policy ({stage})", f"{policy} {policy_error(err, state)}")]
