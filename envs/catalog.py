"""Every environment with a page, by page name: ``SPECS``, the one place both platforms meet.

Each platform declares its ``EnvSpec`` in its own folder (``fmpc_shield.envs.car.spec``,
``fmpc_shield.envs.quadrotor.spec``); the documentation site renders ``docs/envs/<name>.md``
from ``SPECS[name]`` (``docs/hooks/fmpc_docs.py``) and ``tests/test_docs.py`` holds each spec
to its environment. A new environment adds its entry here.
"""

from __future__ import annotations

from fmpc_shield.envs.car.spec import ACKERMANN
from fmpc_shield.envs.quadrotor.spec import QUADROTOR
from fmpc_shield.envs.spec import EnvSpec

__all__ = ["SPECS"]

#: Every environment with a page, by page name (``docs/envs/<name>.md``).
SPECS: dict[str, EnvSpec] = {"ackermann": ACKERMANN, "quadrotor": QUADROTOR}
