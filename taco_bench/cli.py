"""What the command-line tools share: exit statuses, one-line refusals, and the parsing
of the arguments more than one of them takes (``--seeds``, ``--log``, ``--video``).

Every tool (``evaluate``, ``sweep``, ``submit``, ``leaderboard``, ``export``, ``plot``)
refuses a bad command line or input in one line, ``error: ...``, with one of the exit
statuses below, so that scripts can tell a typo from a run that cannot continue.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from taco_bench.cards.seeding import SeedError, check_seed
from taco_bench.logs.sinks import check_sinks

EXIT_USAGE = 2  # the command line named something that does not exist
EXIT_RUN = 3  # a run folder or checkpoint is not in a state to continue
EXIT_OS = 1  # the operating system refused a read or write (permission, disk full, ...)
EXIT_METHOD = 4  # the method failed: its update or act raised, or it acted with NaN or Inf
EXIT_INTERRUPTED = 130  # 128 + SIGINT


MAX_SEEDS = 10_000  # seeds one command may name (each is a run): a range is checked
# against it before it is expanded, so 0-4294967295 is refused, not a MemoryError


def add_version_flag(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--version``: the package's version, and the versions a record's numbers depend on
    are in every record (versions); this answers without importing torch."""
    from taco_bench import __version__

    parser.add_argument("--version", action="version",
                        version=f"{parser.prog} (taco-bench {__version__})")
    return parser


class OneLineParser(argparse.ArgumentParser):
    """argparse, with a bad command line refused in one line, ``error: ...`` and exit
    status 2, instead of the usage and then the error; every tool has ``--version``."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        add_version_flag(self)

    def error(self, message: str):  # type: ignore[override]
        self.exit(EXIT_USAGE, f"error: {message} (see {self.prog} --help)\n")


def one_line(err: object) -> str:
    """An error's message on one line (a refusal is one line, whatever raised it)."""
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip())


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' or '0-4' (inclusive) -> a list of seeds."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part[1:]:
                first_text, last_text = part.split("-", 1)
                first, last = int(first_text), int(last_text)
            else:
                first = last = int(part)
            check_seed(first)
            check_seed(last)
            if last < first:
                raise argparse.ArgumentTypeError(
                    f"seed range {part} runs downwards: write it {last}-{first}")
            if len(seeds) + last - first + 1 > MAX_SEEDS:
                raise argparse.ArgumentTypeError(
                    f"seeds {text} name more than {MAX_SEEDS} seeds, and each seed is a run: "
                    f"name at most {MAX_SEEDS} (e.g. 0-{MAX_SEEDS - 1}) in one command")
            seeds.extend(range(first, last + 1))
    except SeedError as err:  # a ValueError too: before the next clause
        raise argparse.ArgumentTypeError(str(err)) from None
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds look like 0,1,2 or 0-4, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"seeds must be distinct and >= 0, got {text!r}")
    return seeds


def parse_video(value: str | None) -> Path | None:
    """``--video DIR`` as an absolute folder (a resume from elsewhere writes to the same
    place), once its writer and offscreen rendering are known to work here."""
    if value is None:
        return None
    from taco_bench.loop.video import check_video

    check_video()
    return Path(value).expanduser().resolve()


def parse_sinks(values: list[str]) -> tuple[str, ...]:
    """``--log tensorboard --log wandb`` or ``--log tensorboard,wandb``: the sinks, each once."""
    names = [name.strip() for value in values for name in value.split(",") if name.strip()]
    sinks = tuple(dict.fromkeys(names))
    check_sinks(sinks)
    return sinks


def add_signing_flags(parser: argparse.ArgumentParser) -> None:
    """--sign-key and --signer: who signs the stamps a re-evaluation (--verify) writes."""
    parser.add_argument("--sign-key", metavar="KEY", default=None,
                        help="with --verify: sign each stamp with this SSH private key "
                        "(Ed25519, ssh-keygen -Y sign); a stamp counts only where "
                        "results/allowed_signers lists its key for --signer")
    parser.add_argument("--signer", metavar="NAME", default=None,
                        help="with --sign-key: your name as results/allowed_signers lists it")


def signing_from(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """The Signing the flags name (taco_bench.records.stamps), or None."""
    from taco_bench.records.stamps import Signing

    if (args.sign_key is None) != (args.signer is None):
        parser.error("--sign-key and --signer go together: the key signs, the name says whose")
    if args.sign_key is None:
        return None
    if not Path(args.sign_key).is_file():
        parser.error(f"--sign-key {args.sign_key}: no such file (an SSH private key: "
                     "ssh-keygen -t ed25519 makes one)")
    return Signing(args.signer, Path(args.sign_key))
