"""Releases: the changelog covers the package's version, a plugin written against the
0.1 (duck-typed) contract loads with one deprecation warning, and the sdist holds what
a rebuild of the wheel needs."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tarfile
import textwrap
import warnings
import zipfile
from pathlib import Path

import pytest
import torch
from packaging.version import Version

import taco_bench
from taco_bench.methods.base import Method, TaskSpec
from taco_bench.methods.registry import (
    DUCK_TYPED_REFUSED_FROM,
    MethodContractDeprecation,
    PluginWarning,
    available_methods,
    get_method,
)

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
CHANGELOG = REPO / "CHANGELOG.md"
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
PACKAGE_VERSION = Version(PYPROJECT["project"]["version"])
ENTRY = re.compile(r"^## \[(?P<version>[^\]]+)\] - (?P<date>\S+)\s*$", re.MULTILINE)


def changelog_entries() -> dict[Version, str]:
    """version -> its date ('Unreleased' allowed), in the file's order."""
    return {Version(m["version"]): m["date"] for m in ENTRY.finditer(CHANGELOG.read_text())}


def entry_text(version: Version) -> str:
    text = CHANGELOG.read_text()
    starts = [(Version(m["version"]), m.start()) for m in ENTRY.finditer(text)]
    for i, (found, start) in enumerate(starts):
        if found == version:
            end = starts[i + 1][1] if i + 1 < len(starts) else text.index("\n## Versioning")
            return text[start:end]
    raise AssertionError(f"no entry {version}")


# -- the changelog ---------------------------------------------------------------------

def test_the_package_version_has_a_changelog_entry():
    entries = changelog_entries()
    assert PACKAGE_VERSION in entries, (
        f"pyproject.toml says {PACKAGE_VERSION}, which CHANGELOG.md has no '## [{PACKAGE_VERSION}]"
        " - DATE' entry for: add one (breaking changes first)")
    installed = taco_bench.__version__  # the metadata this environment installed
    if installed != "0+unknown":
        assert Version(installed) in entries, f"installed taco-bench {installed}: no entry"


def test_changelog_entries_are_dated_newest_first_and_only_the_newest_unreleased():
    entries = changelog_entries()
    versions = list(entries)
    assert versions == sorted(versions, reverse=True), versions
    for version, date in entries.items():
        if date == "Unreleased":
            # a version not out yet sits above every released one, and above the
            # package's own version only while it is not out
            assert version == versions[0], f"{version} is Unreleased below a newer entry"
        else:
            assert re.fullmatch(r"\d{4}-\d{2}-\d{2}", date), f"{version}: date {date!r}"
            assert version <= PACKAGE_VERSION, (
                f"{version} is dated (released) but the package says {PACKAGE_VERSION}")


def test_breaking_changes_come_first_in_each_entry():
    for version in changelog_entries():
        sections = re.findall(r"^### (.+)$", entry_text(version), re.MULTILINE)
        assert sections, f"{version} has no sections"
        if "Breaking" in sections:
            assert sections[0] == "Breaking", f"{version}: {sections}"


def test_the_changelog_names_the_record_schema_the_code_writes():
    """A schema bump is a breaking change: the version records/types.py writes is named."""
    schema = re.search(r"^SCHEMA_VERSION = (\d+)", (REPO / "taco_bench" / "records" / "types.py")
                       .read_text(), re.MULTILINE)
    assert schema, "records/types.py defines no SCHEMA_VERSION"
    assert f"schema {schema[1]}" in CHANGELOG.read_text().lower(), (
        f"records/evidence_files.py writes record schema {schema[1]}; CHANGELOG.md never names it")


def test_the_duck_typed_contract_is_refused_from_the_version_that_said_so():
    """The adapter lives one minor version: at DUCK_TYPED_REFUSED_FROM it must go."""
    assert Version(DUCK_TYPED_REFUSED_FROM) > PACKAGE_VERSION, (
        f"taco-bench {PACKAGE_VERSION} still adopts duck-typed method classes, which the "
        f"changelog says {DUCK_TYPED_REFUSED_FROM} refuses: remove _adopt_duck_typed")
    assert f"**{DUCK_TYPED_REFUSED_FROM} refuses it**" in entry_text(Version("0.2.0"))


# -- a plugin written against the 0.1 contract -------------------------------------------

DUCK_PLUGIN = '''
"""A method written against taco-bench 0.1: duck-typed, no Method base."""
from dataclasses import dataclass
from typing import ClassVar

import torch


@dataclass(frozen=True)
class DuckConfig:
    batch_size: int = 20
    replay_capacity: int = 1000
    updates_per_vector_step: int = 1


class {cls}:
    """Zero actions, no learning to speak of."""

    name: ClassVar[str] = "{package}:duck"
    Config: ClassVar[type] = DuckConfig
    protocol_kinds: ClassVar[frozenset] = frozenset({{"mtrl"}})

    def __init__(self, config, spec, device, seed):
        super().__init__()  # as a plain class may: object.__init__
        self.config, self.spec = config, spec
        self.steps = 0

    def act(self, obs, task_ids, deterministic):
        return torch.zeros(obs.shape[0], self.spec.action_dim)

    def update(self, batch):
        self.steps += 1
        return {{"loss": 0.0}}

    def state_dict(self):
        return {{"steps": self.steps}}

    def load_state_dict(self, state):
        self.steps = state["steps"]
{extra}'''


def install_plugin(root: Path, package: str, cls: str = "Duck", extra: str = "") -> str:
    """A real distribution on sys.path: the module and its dist-info entry point."""
    (root / package).mkdir(parents=True)
    (root / package / "__init__.py").write_text("")
    (root / package / "method.py").write_text(
        DUCK_PLUGIN.format(cls=cls, package=package, extra=textwrap.indent(extra, "    ")))
    info = root / f"{package}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {package}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        f"[taco_bench.methods]\nduck = {package}.method:{cls}\n")
    return f"{package}:duck"


def test_a_duck_typed_plugin_is_accepted_with_the_defaults_and_one_deprecation(
        tmp_path, monkeypatch):
    name = install_plugin(tmp_path, "duckplug_ok")
    monkeypatch.syspath_prepend(str(tmp_path))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")  # Python's own once-per-place filter is off
        methods = available_methods()
        available_methods()  # the CLI looks methods up more than once
        cls = get_method(name).load()
        card = get_method(name).card()
    deprecations = [w for w in seen if issubclass(w.category, DeprecationWarning)]
    assert len(deprecations) == 1, [str(w.message) for w in deprecations]
    assert deprecations[0].category is MethodContractDeprecation
    message = str(deprecations[0].message)
    assert "Duck does not subclass taco_bench.methods.base.Method" in message
    assert "'class Duck(Method):'" in message and DUCK_TYPED_REFUSED_FROM in message
    assert not [w for w in seen if issubclass(w.category, PluginWarning)]
    assert name in methods

    # the class the runner gets is a Method, the plugin's members first
    assert issubclass(cls, Method) and cls.__name__ == "Duck"
    assert cls.__doc__.startswith("Zero actions") and card.description == (
        "Zero actions, no learning to speak of.")
    assert cls.transfer_modes == frozenset({"finetune"}) and cls.learns is True
    assert cls.needs_source is False and cls.stackable is False
    spec = TaskSpec(39, 4, ("reach-v3", "push-v3"))
    agent = cls(card.config, spec, torch.device("cpu"), 0)
    actions = agent.act(torch.zeros(3, 39), torch.zeros(3, dtype=torch.long), True)
    assert actions.shape == (3, 4)
    agent.update(None)
    # the hooks the 0.1 contract did not have, as Method's defaults
    assert agent.policy_state() == {"steps": 1}
    fresh = cls(card.config, spec, torch.device("cpu"), 0)
    fresh.load_policy_state(agent.policy_state())
    assert fresh.steps == 1
    assert agent.compile_update("default") is False
    assert agent.explore(None, None) is None and agent.initial_task_probs() is None
    assert agent.propose_task_probs(0) is None and agent.diagnostics() == {}
    assert tuple(agent.temperatures()) == () and agent.updates == 0
    assert agent.trains_during_exploration is False


def test_a_duck_typed_plugin_lacking_members_is_refused_naming_them(tmp_path, monkeypatch):
    name = install_plugin(tmp_path, "duckplug_short", cls="Short")
    source = tmp_path / "duckplug_short" / "method.py"
    text = source.read_text().replace('    Config: ClassVar[type] = DuckConfig\n', "")
    text = text.replace("    def act(self, obs, task_ids, deterministic):", "    def _act(self):")
    source.write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        methods = available_methods()
    assert name not in methods
    refusals = [str(w.message) for w in seen if issubclass(w.category, PluginWarning)]
    assert len(refusals) == 1, refusals
    assert "does not subclass taco_bench.methods.base.Method and lacks Config, act()" in (
        refusals[0])
    assert not [w for w in seen if issubclass(w.category, DeprecationWarning)]


def test_a_duck_typed_transfer_plugin_is_told_start_transfer_is_from_source(
        tmp_path, monkeypatch):
    extra = ("needs_source = True\n\n"
             "def start_transfer(self, source_state, mode):\n"
             "    self.steps = source_state['steps']\n")
    name = install_plugin(tmp_path, "duckplug_transfer", extra=extra)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.warns(PluginWarning) as seen:
        methods = available_methods()
    assert name not in methods
    message = " ".join(str(w.message) for w in seen if "duckplug_transfer" in str(w.message))
    assert "needs_source is set but from_source is not implemented" in message
    assert "start_transfer(source_state, mode) is now the classmethod from_source" in message


def test_the_cli_shows_the_deprecation_once_by_default(tmp_path):
    """Python hides DeprecationWarnings outside __main__: the author must still see it."""
    name = install_plugin(tmp_path, "duckplug_cli")
    env = {key: value for key, value in os.environ.items() if key != "PYTHONWARNINGS"}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), env.get("PYTHONPATH", "")])
    listing = subprocess.run([sys.executable, "-m", "taco_bench.evaluate", "--list"],
                             capture_output=True, text=True, env=env, timeout=300,
                             cwd=tmp_path)
    assert listing.returncode == 0, listing.stderr
    assert name in listing.stdout
    assert listing.stderr.count("MethodContractDeprecation") == 1, listing.stderr
    assert "class Duck(Method)" in listing.stderr


# -- the sdist -------------------------------------------------------------------------

def test_the_sdist_holds_the_cards_and_data_and_rebuilds_the_wheel(tmp_path):
    """Built as a release builds it (hatchling from the tree, under a second)."""
    dist = tmp_path / "dist"
    built = subprocess.run([sys.executable, "-m", "hatchling", "build", "-t", "sdist",
                            "-d", str(dist)], cwd=REPO, capture_output=True, text=True,
                           timeout=120)
    assert built.returncode == 0, built.stderr
    (sdist,) = dist.glob("taco_bench-*.tar.gz")
    with tarfile.open(sdist) as archive:
        archive.extractall(tmp_path / "src", **(
            {"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    (root,) = (tmp_path / "src").iterdir()
    needed = [path.relative_to(REPO) for folder in ("envs", "protocols", "baselines")
              for path in (REPO / folder).rglob("*.toml")]
    needed += [Path(p) for p in ("taco_bench/data/task-embeddings.json",
                                 "taco_bench/data/reported.toml", "pyproject.toml",
                                 "README.md", "CHANGELOG.md", "SUBMITTING.md",
                                 "docs/FIDELITY.md", "scripts/embed_tasks.py")]
    assert any(p.parts[0] == "envs" and p.parts[1] == "tasks" for p in needed)
    missing = [str(p) for p in needed if not (root / p).is_file()]
    assert not missing, f"the sdist lacks {missing}"

    # a wheel rebuilt from the sdist alone packs every card as taco_bench/_cards
    rebuilt = subprocess.run([sys.executable, "-m", "hatchling", "build", "-t", "wheel",
                              "-d", str(tmp_path / "wheel")], cwd=root,
                             capture_output=True, text=True, timeout=120)
    assert rebuilt.returncode == 0, rebuilt.stderr
    (wheel,) = (tmp_path / "wheel").glob("taco_bench-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    cards = [f"taco_bench/_cards/{p.as_posix()}" for p in needed if p.parts[0] in
             ("envs", "protocols", "baselines")]
    assert not [c for c in cards if c not in names]
    assert "taco_bench/data/task-embeddings.json" in names
