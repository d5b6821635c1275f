"""What the golden-update scripts (``scripts/golden_*.py``) share.

Each of those scripts runs twice: on our side, in the project's environment, it builds
the inputs from our code, starts itself again as a child (``--side <official>``) in the
official code's own virtual environment, and writes the fixture from what the child
returns; on the official side it runs that code's update. This module serves both
sides, so at module level it imports the standard library alone: torch only inside the
functions that need it (the Meta-World+ child has jax and no torch), nothing of
taco_bench. A script finds it as ``python scripts/golden_x.py`` puts the script's folder
first on ``sys.path``, and the child is started the same way (see :func:`run_child`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO / "tests" / "data" / "golden"  # where the fixtures live: --out's default


# -- our side: the command line, the pinned commit, the child, the fixture ----------------
def parser(doc: str, checkout: str, repository: str, commit: str, python_help: str,
           python: str = "--python") -> argparse.ArgumentParser:
    """A script's parser, described by its docstring's first paragraph: ``checkout`` (the
    official code's folder, required), ``python`` (the Python of its environment, this
    one by default) and ``--out`` (the fixtures' folder). The script adds its own, then
    calls :func:`parse`."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument(checkout, type=Path, required=True,
                        help=f"a checkout of {repository} at {commit[:8]}")
    parser.add_argument(python, default=sys.executable, help=python_help)
    parser.add_argument("--out", type=Path, default=GOLDEN)
    return parser


def parse(parser: argparse.ArgumentParser, side: str,
          argv: Sequence[str] | None = None) -> argparse.Namespace:
    """``argv`` parsed, with the child's hidden arguments added: ``--side`` (``ours``, or
    ``side`` in the child), ``--inputs`` and ``--result`` (its two files)."""
    parser.add_argument("--side", choices=("ours", side), default="ours",
                        help=argparse.SUPPRESS)  # the child runs --side <side>
    parser.add_argument("--inputs", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def check_pinned(checkout: Path, commit: str) -> None:
    """Refuses a checkout at another commit than the pinned one: its git HEAD, or, where
    it is no git checkout, the commit its ``PINNED_COMMIT`` file names; with neither, the
    folder is taken as the pinned commit's."""
    head = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"],
                          capture_output=True, text=True)
    pinned = checkout / "PINNED_COMMIT"
    found = head.stdout.strip() if head.returncode == 0 else (
        pinned.read_text().strip() if pinned.exists() else commit)
    if found != commit:
        raise SystemExit(f"{checkout} is at {found}, not {commit}")


def run_child(python: str, script: str, side: str, checkouts: Sequence[str],
                 inputs: Any, *, save: Callable[[Any, Path], None] | None = None,
                 load: Callable[[Path], Any] | None = None, suffix: str = ".pt",
                 env: dict[str, str] | None = None) -> Any:
    """The official side's result: ``inputs`` saved in a temporary folder (``save``,
    torch.save by default), the script run by ``python`` (the official environment's) as
    ``script --side <side> <checkouts> --inputs <file> --result <file>``, its result read
    back (``load``, torch.load by default). The child runs the script by its path, so its
    folder, and this module, are on the child's ``sys.path`` too."""
    if save is None or load is None:
        import torch

        save = save or torch.save
        load = load or torch.load
    with tempfile.TemporaryDirectory() as tmp:
        inputs_path, result_path = Path(tmp) / f"inputs{suffix}", Path(tmp) / f"result{suffix}"
        save(inputs, inputs_path)
        subprocess.run([python, script, "--side", side, *checkouts, "--inputs",
                        str(inputs_path), "--result", str(result_path)], check=True, env=env)
        return load(result_path)


def write_fixture(out: Path, name: str, fixture: dict[str, Any], note: str) -> Path:
    """``fixture`` written as ``<out>/<name>.json`` (indent 1, a final newline; ``out``
    made where it is missing), and its path printed with ``note``."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    path.write_text(json.dumps(fixture, indent=1) + "\n")
    print(f"{path}: {note}")
    return path


# -- the official side ---------------------------------------------------------------------
def install_shims(folder: Path, shims: dict[str, str]) -> None:
    """Each of ``shims`` (a path under ``folder`` -> its text) written, and ``folder`` put
    first on ``sys.path``."""
    for name, text in shims.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    sys.path.insert(0, str(folder))


def recording_step(optimizer: Any, part: str, norms: dict[str, float]) -> Any:
    """The optimiser's step, first noting the global norm of the gradients it steps on."""
    import torch

    original = optimizer.step

    def step(*args: Any, **kwargs: Any) -> Any:
        grads = [p.grad.double() for group in optimizer.param_groups for p in group["params"]
                 if p.grad is not None]
        norms[part] = torch.sqrt(sum(g.pow(2).sum() for g in grads)).item() if grads else 0.0
        return original(*args, **kwargs)

    return step
