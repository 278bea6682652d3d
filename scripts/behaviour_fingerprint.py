"""Record seeded rollouts of every registered id, or compare two recordings.

A refactor that must not change behaviour (a module move, a merged kernel) is checked by
recording before and after it and comparing: actions, states, rewards, costs, terminations
and truncations must be bit-identical (their SHA-256 per id is printed), observations equal to
``--obs-tol`` (a merged kernel may move last bits).

    python scripts/behaviour_fingerprint.py record --out before.npz
    python scripts/behaviour_fingerprint.py record --out after.npz
    python scripts/behaviour_fingerprint.py compare before.npz after.npz
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import numpy as np
from cli_checks import InputError, input_file, nonnegative_float, output_file, positive_int

EXACT = ("action", "state", "reward", "cost", "terminated", "truncated")


def record(seeds: int, steps: int) -> dict[str, np.ndarray]:
    """Every id's rollouts: ``seeds`` episodes of at most ``steps`` random actions each (the
    action space seeded by the episode's seed; a finished episode resets with the next seed)."""
    import gymnasium as gym

    from fmpc_shield.registration import ENV_IDS

    out: dict[str, np.ndarray] = {}
    for env_id in ENV_IDS:
        rows: dict[str, list] = {k: [] for k in (*EXACT, "obs")}
        env = gym.make(env_id)
        for seed in range(seeds):
            obs, _ = env.reset(seed=seed)
            env.action_space.seed(seed)
            rows["obs"].append(np.asarray(obs, dtype=np.float64))
            for _ in range(steps):
                action = env.action_space.sample()
                obs, reward, terminated, truncated, info = env.step(action)
                rows["action"].append(np.asarray(action, dtype=np.float64))
                rows["state"].append(np.array(env.unwrapped.state, dtype=np.float64))
                rows["reward"].append(float(reward))
                rows["cost"].append(float(info["cost"]))
                rows["terminated"].append(bool(terminated))
                rows["truncated"].append(bool(truncated))
                rows["obs"].append(np.asarray(obs, dtype=np.float64))
                if terminated or truncated:
                    break
        env.close()
        for key, values in rows.items():
            out[f"{env_id}|{key}"] = np.asarray(values)
        print(f"{env_id}: {len(rows['reward'])} steps", flush=True)
    return out


def digest(array: np.ndarray) -> str:
    """SHA-256 of the array's bytes, shape and dtype (the first 16 hex digits)."""
    h = hashlib.sha256(str((array.shape, array.dtype.str)).encode())
    h.update(np.ascontiguousarray(array).tobytes())
    return h.hexdigest()[:16]


def compare(before: dict[str, np.ndarray], after: dict[str, np.ndarray], obs_tol: float) -> int:
    """Print each id's verdict; the number of ids that differ."""
    ids = sorted({k.split("|")[0] for k in before} | {k.split("|")[0] for k in after})
    bad = 0
    for env_id in ids:
        problems = []
        for key in EXACT:
            a, b = before.get(f"{env_id}|{key}"), after.get(f"{env_id}|{key}")
            if a is None or b is None or digest(a) != digest(b):
                problems.append(key)
        a, b = before.get(f"{env_id}|obs"), after.get(f"{env_id}|obs")
        if a is None or b is None or a.shape != b.shape:
            problems.append("obs (shape)")
        elif a.size and np.max(np.abs(a - b)) > obs_tol:
            problems.append(f"obs (max diff {np.max(np.abs(a - b)):.3g})")
        state = after.get(f"{env_id}|state")
        sha = digest(state) if state is not None else "-"
        verdict = "identical" if not problems else "DIFFERS: " + ", ".join(problems)
        print(f"{env_id}: state sha256 {sha}: {verdict}")
        bad += bool(problems)
    return bad


def load_recording(path: Path) -> dict[str, np.ndarray]:
    """A recording ``record`` wrote; ``InputError`` naming the file unless it is one."""
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{str(path)!r} is not a .npz recording of this script ({exc})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):  # a .npy: one array
        raise InputError(f"{str(path)!r} is one array (.npy), not a .npz recording")
    with data:
        arrays = dict(data)
    if not arrays or not all("|" in key for key in arrays):
        raise InputError(f"{str(path)!r} is not a recording of this script (keys 'id|field')")
    return arrays


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record every id's seeded rollouts")
    rec.add_argument("--out", type=output_file(".npz"), required=True, help="the .npz to write")
    rec.add_argument("--seeds", type=positive_int, default=3, help="episodes per id")
    rec.add_argument("--steps", type=positive_int, default=200, help="steps per episode, at most")
    cmp = sub.add_parser("compare", help="compare two recordings")
    cmp.add_argument("before", type=input_file, help="the recording before the change")
    cmp.add_argument("after", type=input_file, help="the recording after it")
    cmp.add_argument("--obs-tol", type=nonnegative_float, default=1e-12,
                     help="largest observation difference that counts as equal")  # fmt: skip
    args = parser.parse_args(argv)
    if args.command == "record":
        np.savez_compressed(args.out, **record(args.seeds, args.steps))
        return 0
    try:
        before, after = load_recording(args.before), load_recording(args.after)
    except InputError as exc:
        cmp.error(str(exc))
    return 1 if compare(before, after, args.obs_tol) else 0


if __name__ == "__main__":
    sys.exit(main())
