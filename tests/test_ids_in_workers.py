"""Ids that resolve in any process: the module-qualified form ``"fmpc_shield:<id>"``.

Gymnasium 1.x loads no plugin entry points, so a process that never imported the package (an
RLlib env runner, a spawned ``AsyncVectorEnv`` worker) does not know the ``fmpc_shield/...``
ids; ``gymnasium.make("fmpc_shield:fmpc_shield/...")`` imports the module first
(``docs/envs/index.md``, "Ids in worker processes"). Each test starts a fresh interpreter that
has not imported the package.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from fmpc_shield.registration import ENV_IDS, SHIELDED_ENV_ID


def _fresh(code: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``python -c code args...`` in a fresh interpreter (no ``fmpc_shield`` imported)."""
    prelude = "import sys\nassert 'fmpc_shield' not in sys.modules\n"
    return subprocess.run(
        [sys.executable, "-c", prelude + textwrap.dedent(code), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_a_fresh_interpreter_makes_and_steps_every_id_in_the_module_qualified_form():
    code = """
        import json
        import gymnasium as gym
        from gymnasium.error import NamespaceNotFound

        ids = json.loads(sys.argv[1])
        try:  # before anything imported the package, the plain id is unknown
            gym.make(ids[0])
        except NamespaceNotFound:
            pass
        else:
            raise AssertionError("the plain id resolved without importing fmpc_shield")
        assert "fmpc_shield" not in sys.modules
        stepped = []
        for env_id in ids:
            env = gym.make(f"fmpc_shield:{env_id}")
            env.reset(seed=0)
            _, _, _, _, info = env.step(env.action_space.sample())
            assert env.spec.id == env_id, env.spec.id
            stepped.append([env_id, float(info["cost"])])
            env.close()
        print(json.dumps(stepped))
        """
    out = _fresh(code, json.dumps(list(ENV_IDS)))
    assert out.returncode == 0, out.stderr
    stepped = json.loads(out.stdout.strip().splitlines()[-1])
    assert [env_id for env_id, _ in stepped] == list(ENV_IDS)
    assert all(cost in (0.0, 1.0) for _, cost in stepped)


@pytest.mark.slow
def test_spawned_async_vector_workers_resolve_the_module_qualified_id():
    """Workers started with ``spawn`` import nothing of the parent's: the docs' example."""
    code = """
        import gymnasium as gym

        vec = gym.make_vec(
            "fmpc_shield:" + sys.argv[1], num_envs=2, vectorization_mode="async",
            vector_kwargs={"context": "spawn"},
        )
        vec.reset(seed=0)
        _, _, _, _, infos = vec.step(vec.action_space.sample())
        vec.close()
        print(infos["cost"].dtype, infos["cost"].shape)
        """
    out = _fresh(code, SHIELDED_ENV_ID)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["float32", "(2,)"]
