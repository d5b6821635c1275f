"""A run request (one seed of a method through a protocol) and the folder it owns.

Layout of ``--out``::

    <out>/<protocol>/<method>/<budget>/seed-<n>/      run.json, result.json
        metrics.jsonl, checkpoint.pt, best.pt            (MTRL: the one stage)
        <target>/metrics.jsonl, checkpoint.pt, ...       (transfer: one stage per target)
    <out>/sources/<method>/<task-set>/<budget>/seed-<n>-<key>/   source MTRL runs

A source stage that an MTRL protocol trains as it is (mtrl-mt10's is MT10's source
stage: ``cards/twins.py``) has no folder under ``sources/``: that protocol's run folder
is the source run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

from taco_bench.cards.protocols import ProtocolCard, load_protocol
from taco_bench.methods.registry import MethodEntry, get_method
from taco_bench.records.types import Record, ResultError, load_record
from taco_bench.store.reading import InputFileError, load_json
from taco_bench.store.run_files import REQUEST_FILE, RESULT_FILE, RunDirError, folder_name

if TYPE_CHECKING:  # torch and the vector env load only when a run starts (--help is instant)
    import torch

    from taco_bench.envs.vector import VectorMode

# torch.compile's modes; "auto" is reduce-overhead (CUDA graphs) on CUDA, else default
CompileMode = Literal["auto", "default", "reduce-overhead", "max-autotune"]
COMPILE_MODES: tuple[str, ...] = get_args(CompileMode)


class DeviceError(RuntimeError):
    """The asked-for device is not there."""


@dataclass(frozen=True)
class RunRequest:
    method: MethodEntry
    protocol: ProtocolCard
    budget: str
    seed: int
    out: Path
    device: str = "auto"
    vector_mode: VectorMode = "async"
    overrides: tuple[str, ...] = ()  # the --set items, as typed
    source: Path | None = None  # transfer: an existing MTRL run to transfer from
    compile: CompileMode | None = None  # --compile: speed only, never results
    stack: tuple[int, ...] = ()  # --stack: the seeds trained with this one (itself included)
    log: tuple[str, ...] = ()  # --log: sinks fed from metrics.jsonl (logs/sinks.py)
    video: Path | None = None  # --video: the final evaluation's MP4s under it (loop/video.py)

    def as_dict(self) -> dict[str, Any]:  # run.json's object (its --set values are open)
        return {"method": self.method.name, "protocol": self.protocol.name,
                "budget": self.budget, "seed": self.seed, "out": str(self.out),
                "device": self.device, "vector_mode": self.vector_mode,
                "overrides": list(self.overrides),
                "source": None if self.source is None else str(self.source),
                "compile": self.compile, "stack": list(self.stack), "log": list(self.log),
                "video": None if self.video is None else str(self.video)}


def run_dir_for(request: RunRequest) -> Path:
    return (Path(request.out) / request.protocol.name / folder_name(request.method.name)
            / request.budget / f"seed-{request.seed}")


def _saved_request(run_dir: Path) -> dict[str, Any]:  # run.json as read, before its checks
    path = Path(run_dir) / REQUEST_FILE
    try:
        saved = load_json(path, "run request")
    except FileNotFoundError:
        raise RunDirError(f"{run_dir} is not a run folder (no {REQUEST_FILE})") from None
    except InputFileError as err:  # not JSON, a FIFO, nested 100,000 deep, ...
        raise RunDirError(f"{path} is corrupt ({err.reason}); it was left untouched") from None
    if not isinstance(saved, dict):
        raise RunDirError(f"{path} is corrupt (a JSON {type(saved).__name__}, not the "
                          "object a run request is); it was left untouched")
    for key, (kind, words) in _SAVED_FIELDS.items():
        value = saved.get(key)
        if key not in saved or not isinstance(value, kind) or isinstance(value, bool):
            found = f"has no {key!r}" if key not in saved else f"its {key!r} is {value!r}"
            raise RunDirError(f"{path} is corrupt ({found}, where a run request holds "
                              f"{words}); it was left untouched")
    return saved


# What every run.json holds, and what of it a resume reads before anything else (the
# fields added later, compile, stack, log and video, default when they are absent).
_SAVED_FIELDS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "method": (str, "a string"), "protocol": (str, "a string"), "budget": (str, "a string"),
    "seed": (int, "an integer"), "device": (str, "a string"),
    "vector_mode": (str, "a string"), "overrides": (list, "a list"),
    "source": ((str, type(None)), "a string or null")}


# What makes two requests the same run (device and vector mode give the same numbers).
_SAME_RUN_KEYS = ("method", "protocol", "budget", "seed", "overrides", "source")


def holds_request(run_dir: Path, request: RunRequest) -> bool:
    """Whether ``run_dir`` (which has a run.json) was started by this very request."""
    saved, wanted = _saved_request(run_dir), request.as_dict()
    return all(saved.get(key) == wanted[key] for key in _SAME_RUN_KEYS)


def finished_record(request: RunRequest) -> Record | None:
    """The result record of this request's run if it has finished, else None.

    A transfer protocol runs SAC-scratch for its costs, and ``--method sac`` may ask
    for the same run later: both reuse the finished one. A record made by another
    request is not this run's (None); one made under an older protocol card is an
    error, never passed off as current.
    """
    run_dir = run_dir_for(request)
    path = run_dir / RESULT_FILE
    if not path.exists() or not holds_request(run_dir, request):
        return None
    try:
        record = load_record(path)
    except ResultError as err:  # a corrupt record is the run folder's state, said in a line
        raise RunDirError(f"{err}; it was left untouched: restore the file, or move the run "
                          f"folder {run_dir} aside to run again") from None
    if record.protocol_hash != request.protocol.hash:
        raise RunDirError(
            f"{run_dir} holds a finished run of an older {request.protocol.name} card "
            f"(hash {record.protocol_hash}, the card is now {request.protocol.hash}): "
            "choose another --out to run the current card")
    return record


def request_from_run_dir(run_dir: Path) -> RunRequest:
    """The request that started the run in ``run_dir``, placed where ``run_dir`` is now:
    a copied or moved run folder resumes itself (and the source and baseline runs
    beside it), never the folder it was copied from, whatever the current directory."""
    run_dir = Path(run_dir).resolve()
    saved = _saved_request(run_dir)
    layout = (saved["protocol"], folder_name(saved["method"]), saved["budget"],
              f"seed-{saved['seed']}")
    found = (run_dir.parents[2].name, run_dir.parents[1].name, run_dir.parent.name,
             run_dir.name) if len(run_dir.parents) >= 4 else ()
    if found != layout:
        raise RunDirError(
            f"{run_dir} holds a run whose folder would be <out>/{'/'.join(layout)}; a run "
            "folder resumes only where that layout holds (its source and SAC-scratch runs "
            "live under the same <out>): move it back into such a place")
    return RunRequest(
        method=get_method(saved["method"]), protocol=load_protocol(saved["protocol"]),
        budget=saved["budget"], seed=saved["seed"], out=run_dir.parents[3],
        device=saved["device"], vector_mode=saved["vector_mode"],
        overrides=tuple(saved["overrides"]),
        source=None if saved["source"] is None else Path(saved["source"]),
        compile=saved.get("compile"),  # absent in run folders made before --compile
        stack=tuple(saved.get("stack", ())),
        log=tuple(saved.get("log", ())),  # absent in run folders made before --log
        video=None if saved.get("video") is None else Path(saved["video"]),  # and --video
    )


def stage_video_dir(request: RunRequest, stage_dir: Path) -> Path | None:
    """Where a stage's --video MP4s go: the stage's place under --out, under the
    request's video folder (None: no --video)."""
    if request.video is None:
        return None
    try:
        place = Path(stage_dir).resolve().relative_to(Path(request.out).resolve())
    except ValueError:  # a stage outside --out: under its folder's name
        place = Path(Path(stage_dir).name)
    return Path(request.video) / place


def stack_requests(request: RunRequest) -> list[RunRequest]:
    """The requests of every seed stacked with ``request`` (it alone when it is lone),
    for ``--resume`` of one seed's folder: a stack continues as the stack it was."""
    if len(request.stack) < 2:
        return [request]
    return [dataclasses.replace(request, seed=seed) for seed in request.stack]


def resolve_device(name: str) -> torch.device:
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"--device cuda asked for, but this torch ({torch.__version__}) sees "
                          "no CUDA device; use --device cpu, or install a CUDA build of torch")
    return torch.device(name)


def compile_mode(request: RunRequest, device: torch.device) -> str | None:
    """The torch.compile mode a run's updates use (None: eager)."""
    if request.compile == "auto":
        return "reduce-overhead" if device.type == "cuda" else "default"
    return request.compile


def method_fields(cls: type) -> list[str]:
    """The hyper-parameters of a method (its Config's fields): what --set may name."""
    return [f.name for f in dataclasses.fields(cls.Config)]
