"""``python -m fmpc_shield``: fill the compiled kernels' cache ahead of time, and list or clear it.

::

    python -m fmpc_shield warmup [--platforms car,quadrotor] [--steps 3]
    python -m fmpc_shield cache [list|clear]

``warmup`` runs the first steps of each platform's shielded environment (``gym.make`` of its
``...Shielded-v0`` id, in its default scene and in one with moving and appearing barriers,
``reset(seed=0)``, seeded random actions), which compiles exactly the kernels and signatures
those steps compile and writes them to the cache (``fmpc_shield._jit``: ``$NUMBA_CACHE_DIR``
when set); it prints where the cache lives and how long each platform took. Run it once per
machine image or node (or once into a shared ``NUMBA_CACHE_DIR``), and every later process, a
Ray worker's included, loads the kernels instead of compiling them. Exit status 1 when no
folder is writable (nothing can be kept).

``cache list`` prints every key with its size and folders (this key's marked ``*``), ``cache
clear`` removes them all (``fmpc_shield._jit.cache_folders`` and ``clear_cache``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fmpc_shield import _compile_log, _jit, _tiers
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.registration import QUADROTOR_SHIELDED_ENV_ID, SHIELDED_ENV_ID

__all__ = ["PLATFORMS", "main", "warmup"]

#: Each platform's shielded id, what ``warmup`` steps.
PLATFORMS = {"car": SHIELDED_ENV_ID, "quadrotor": QUADROTOR_SHIELDED_ENV_ID}
#: The scenes ``warmup`` steps in, as ``config`` updates: the default one, and one with moving
#: and appearing barriers (their certificates call kernels of their own).
SCENES: tuple[dict[str, Any], ...] = ({}, {"moving": True, "appear": True})


def warmup(platforms: Sequence[str] = tuple(PLATFORMS), steps: int = 3) -> list[dict[str, Any]]:
    """Compile (or load) every kernel the first ``steps`` steps of each platform's shielded
    environment use, in each of ``SCENES``; per platform, its name, the seconds it took and the
    kernel signatures it compiled and loaded (``_jit.kernel_stats``).

    Raises:
        InvalidArgumentError: an unknown platform, or ``steps < 1``.
    """
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown or not platforms:
        raise InvalidArgumentError(
            f"platforms must be some of {', '.join(PLATFORMS)}; got {list(platforms)}"
        )
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise InvalidArgumentError(f"steps must be an integer >= 1, got {steps!r}")
    import gymnasium as gym

    out = []
    with _tiers.compiling():  # a warmup compiles here, never interpreted
        for platform in platforms:
            before, t0 = _jit.kernel_stats(), time.perf_counter()
            for config in SCENES:
                env = gym.make(PLATFORMS[platform], config=config)
                try:
                    env.reset(seed=0)
                    env.action_space.seed(0)
                    for _ in range(steps):
                        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                        if terminated or truncated:
                            env.reset()
                finally:
                    env.close()
            after = _jit.kernel_stats()
            out.append({"platform": platform, "seconds": time.perf_counter() - t0,
                        "compiled": after["compiled"] - before["compiled"],
                        "loaded": after["loaded"] - before["loaded"]})  # fmt: skip
    _jit.flush_compile_log()
    return out


def _platforms(text: str) -> list[str]:
    names = [p.strip() for p in text.split(",") if p.strip()]
    if not names or any(p not in PLATFORMS for p in names):
        raise argparse.ArgumentTypeError(
            f"must be a comma-separated list of {', '.join(PLATFORMS)}, got {text!r}"
        )
    return names


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _run_warmup(args: argparse.Namespace) -> int:
    import numba

    if numba.config.DISABLE_JIT:
        print("NUMBA_DISABLE_JIT is set: the kernels run as Python, nothing to compile")
        return 0
    print(f"fmpc_shield {_version()}, numba {numba.__version__}, kernel key {_jit.source_key()}",
          flush=True)  # fmt: skip
    t0, results = time.perf_counter(), []
    for platform in args.platforms:
        print(f"{platform}: first {args.steps} shielded steps of {len(SCENES)} scenes ...",
              end=" ", flush=True)  # fmt: skip
        (result,) = warmup([platform], args.steps)
        results.append(result)
        print(f"{result['compiled']} kernel signatures compiled, {result['loaded']} loaded "
              f"from the cache, {result['seconds']:.1f} s", flush=True)  # fmt: skip
    total, stats = time.perf_counter() - t0, _jit.kernel_stats()
    if _jit.cache_location() is None:
        print(f"no writable cache folder: the {stats['compiled']} compiled kernels are not kept "
              "(set NUMBA_CACHE_DIR to a writable folder)", file=sys.stderr)  # fmt: skip
        return 1
    print(f"cache: {_compile_log.describe_location()}")
    print(f"done in {total:.1f} s: {stats['ready']} of {stats['declared']} kernels ready "
          f"({stats['compiled']} signatures compiled, {stats['loaded']} loaded); "
          "later processes with this cache load them")  # fmt: skip
    return 0


def _run_cache(args: argparse.Namespace) -> int:
    current = f"{_jit._PREFIX}{_jit.source_key()}"
    if args.action == "clear":
        removed = _jit.clear_cache()
        for path in removed:
            print(f"removed {path}")
        print(f"{len(removed)} folder{'s' * (len(removed) != 1)} removed")
        return 0
    keys: dict[str, list[Path]] = {}
    for path in _jit.cache_folders():
        keys.setdefault(path.name, []).append(path)
    for name in sorted(keys, key=lambda n: (n != current, n)):
        paths = keys[name]
        where = paths[0] if len(paths) == 1 else f"{len(paths)} folders under {_common(paths)}"
        size = sum(map(_size, paths)) / 1e6
        print(f"{'*' if name == current else ' '} {name}  {size:7.2f} MB  {where}")
    n = sum(map(len, keys.values()))
    print(f"{n} folder{'s' * (n != 1)} of {len(keys)} key{'s' * (len(keys) != 1)}; * this "
          f"key; `python -m fmpc_shield cache clear` removes them all")  # fmt: skip
    return 0


def _common(paths: list[Path]) -> Path:
    return Path(os.path.commonpath([str(p) for p in paths]))


def _version() -> str:
    from fmpc_shield import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (module docstring); returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m fmpc_shield",
                                     description=__doc__.split("\n\n")[0])  # fmt: skip
    commands = parser.add_subparsers(dest="command", required=True)
    warm = commands.add_parser("warmup", help="compile every kernel the platforms' steps use")
    warm.add_argument("--platforms", type=_platforms, default=list(PLATFORMS),
                      help=f"comma-separated, of {', '.join(PLATFORMS)} (default all)")  # fmt: skip
    warm.add_argument("--steps", type=_positive, default=3,
                      help="shielded steps per platform (default 3)")  # fmt: skip
    cache = commands.add_parser("cache", help="list or clear the kernel cache's folders")
    cache.add_argument("action", nargs="?", choices=("list", "clear"), default="list")
    args = parser.parse_args(argv)
    return _run_warmup(args) if args.command == "warmup" else _run_cache(args)


if __name__ == "__main__":
    sys.exit(main())
