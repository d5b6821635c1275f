"""taco-bench: multi-task and transfer RL on Meta-World, around the TaCo paper.

Importing the package registers the ``TaCoBench`` gymnasium namespace.
"""

# First, before anything slow is imported: a Ctrl-C while `python -m taco_bench.<tool>`
# loads ends in one line with exit status 130, not a traceback (taco_bench/_startup.py).
from taco_bench._startup import install_for_cli

install_for_cli()

from importlib.metadata import PackageNotFoundError, version  # noqa: E402

try:
    __version__ = version("taco-bench")
except PackageNotFoundError:  # running from a checkout that was never installed
    __version__ = "0+unknown"

from taco_bench.envs.registration import register_envs  # noqa: E402

register_envs()

__all__ = ["__version__", "register_envs"]
