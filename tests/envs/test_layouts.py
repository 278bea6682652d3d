"""Layout files (``fmpc_shield.layout``, ``docs/layouts.md``) and the ``scene_file`` key.

Truth: the barriers a layout builds are checked against what its entries state, computed
here (a box's corners rotated by hand, a point just inside each face of a rotated 3-D box,
the hover state from the model's state layout); every refusal names the source, the entry's
place and the rule (one case per rule); both shipped layouts load and run in their
platform's env, the env's scene being the layout's; the car park is driven by the nominal
goal-seeking policy through the shield to its goal without a violation or an uncertified
step; Gymnasium's and SB3's checkers pass on the car park's ids.
"""

from __future__ import annotations

import builtins
import copy
import fnmatch
import json
import re
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fmpc_shield  # noqa: F401 (registers the ids)
from fmpc_shield.agents.heuristics import goal_seeking_action
from fmpc_shield.barriers import (
    Box,
    Circle,
    ConvexPolygon,
    Ellipse,
    Ellipsoid,
    KeepInBox,
    KeepInEllipse,
    KeepInPolygon,
    MovingBarrier,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.envs import AckermannBarrierEnv, QuadrotorBarrierEnv
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.layout import KINDS
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.registration import (
    ENV_ID,
    QUADROTOR_ENV_ID,
    QUADROTOR_SHIELDED_ENV_ID,
    SHIELDED_ENV_ID,
)
from fmpc_shield.scenarios import LAYOUTS, Layout, load_layout, parse_layout, shipped_layout

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the dev extra's tomli
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]


def yard() -> dict:
    """A small valid car layout (a fresh copy each call)."""
    return {
        "format": 1,
        "name": "yard",
        "platform": "car",
        "arena": {"kind": "keep_in_polygon", "vertices": [[0, 0], [120, 0], [120, 90], [0, 90]]},
        "start": [12.0, 45.0, 0.0, 6.0],
        "goal": [105.0, 45.0],
        "barriers": [
            {"kind": "box", "center": [40, 20], "size": [12.2, 2.44], "angle": 0.5},
            {"kind": "polygon", "vertices": [[60, 60], [70, 60], [70, 70]]},
            {"kind": "circle", "center": [80, 30], "radius": 2.0},
            {"kind": "union", "pieces": [
                {"kind": "box", "center": [90, 70], "size": [20, 1]},
                {"kind": "box", "center": [99.5, 62], "size": [1, 15]}]},
            {"kind": "box", "center": [50, 75], "size": [4.5, 1.8],
             "motion": {"end": [70, 75], "period": 30.0, "phase": 0.5}},
        ],
    }  # fmt: skip


def drone() -> dict:
    """A small valid quadrotor layout."""
    return {
        "format": 1,
        "platform": "quadrotor",
        "arena": {"kind": "keep_in_box", "lower": [0, 0, 0], "upper": [40, 40, 15]},
        "start": [5.0, 5.0, 5.0],
        "goal": [35.0, 35.0, 5.0],
        "barriers": [
            {"kind": "box", "center": [20, 20, 5], "size": [6, 4, 10], "yaw": 0.4, "roll": 0.1},
            {"kind": "sphere", "center": [10, 30, 5], "radius": 2.0},
            {"kind": "ellipsoid", "center": [30, 10, 5], "semi_axes": [3, 2, 1], "yaw": 0.3},
        ],
    }


def write(tmp_path: Path, data: object, name: str = "layout.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


# ------------------------------------------------------------------------------ loading


def test_a_car_layout_builds_what_its_entries_state(tmp_path):
    layout = load_layout(write(tmp_path, yard()))
    assert isinstance(layout, Layout)
    assert (layout.name, layout.platform) == ("yard", "car")
    assert isinstance(layout.arena, KeepInPolygon)
    box, triangle, circle, _, wall_b = layout.static
    c, s = np.cos(0.5), np.sin(0.5)
    corners = [np.array([40, 20]) + sx * 6.1 * np.array([c, s]) + sy * 1.22 * np.array([-s, c])
               for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]  # fmt: skip
    np.testing.assert_allclose(box.vertices, corners, atol=1e-12)
    assert isinstance(triangle, ConvexPolygon) and isinstance(circle, Circle)
    assert circle.radius == 2.0
    np.testing.assert_allclose(wall_b.vertices.min(0), [99.0, 54.5])  # the union's pieces
    (mover,) = layout.moving
    assert isinstance(mover, MovingBarrier) and isinstance(mover.base, ConvexPolygon)
    np.testing.assert_allclose(mover.start, [50.0, 75.0], atol=1e-12)  # its centroid
    assert mover.end.tolist() == [70.0, 75.0] and (mover.period, mover.phase) == (30.0, 0.5)
    assert layout.start.tolist() == [12.0, 45.0, 0.0, 6.0]
    assert layout.goal.tolist() == [105.0, 45.0]


def test_a_quadrotor_layout_builds_rotated_boxes_and_a_hover_start():
    layout = parse_layout(drone(), source="drone")
    assert layout.name == "drone"  # no name: the source's
    assert isinstance(layout.arena, KeepInBox)
    box = layout.static[0]
    assert isinstance(box, Box)
    R = rotation_zyx(0.4, 0.0, 0.1)
    for axis in range(3):  # just inside each face, along the box's own axes
        for sign in (-1.0, 1.0):
            half = np.array([3.0, 2.0, 5.0])[axis]
            point = np.array([20.0, 20.0, 5.0]) + sign * (half - 1e-6) * R[:, axis]
            assert float(box.h(point)) < 0.0
            assert float(box.h(point + sign * 2e-6 * R[:, axis])) > 0.0
    g = Quadrotor().gravity
    # the state is [p, v, alpha, beta, c]: hover is zero velocity, level, thrust g
    assert layout.start.tolist() == [5.0, 5.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, g]


#: A valid entry of every kind, with the class it builds and a point inside its region.
EVERY_KIND = {
    ("car", "circle"): ({"center": [10, 10], "radius": 2}, Circle, [10, 11]),
    ("car", "ellipse"): ({"center": [10, 10], "semi_axes": [3, 2], "angle": 0.5}, Ellipse,
                         [10, 10]),
    ("car", "polygon"): ({"vertices": [[0, 0], [4, 0], [0, 4]]}, ConvexPolygon, [1, 1]),
    ("car", "box"): ({"center": [5, 5], "size": [4.5, 1.8]}, ConvexPolygon, [7, 5.8]),
    ("car", "keep_in_ellipse"): ({"center": [0, 0], "semi_axes": [50, 40]}, KeepInEllipse, [45, 0]),
    ("car", "keep_in_polygon"): ({"vertices": [[0, 0], [9, 0], [0, 9]]}, KeepInPolygon, [1, 1]),
    ("car", "keep_in_box"): ({"center": [0, 0], "size": [50, 40], "angle": 0.1}, KeepInPolygon,
                             [24, 0]),
    ("quadrotor", "sphere"): ({"center": [1, 2, 3], "radius": 1}, Sphere, [1, 2, 3.9]),
    ("quadrotor", "ellipsoid"): ({"center": [1, 2, 3], "semi_axes": [3, 2, 1], "pitch": 0.2},
                                 Ellipsoid, [1, 2, 3.5]),
    ("quadrotor", "box"): ({"center": [1, 2, 3], "size": [2, 2, 2], "yaw": 0.3}, Box, [1.9, 2, 3]),
    ("quadrotor", "keep_in_box"): ({"lower": [0, 0, 0], "upper": [9, 9, 9]}, KeepInBox, [8, 8, 8]),
}  # fmt: skip


@pytest.mark.parametrize("platform, kind", [k for k in KINDS if KINDS[k].role != "union"])
def test_every_kind_builds_its_class(platform, kind):
    entry, cls, point = EVERY_KIND[(platform, kind)]
    data = drone() if platform == "quadrotor" else yard()
    where = "arena" if KINDS[(platform, kind)].role == "keep_in" else "barriers"
    if where == "arena":
        data["arena"] = {"kind": kind, **entry}
        data["start"] = point + ([0.0, 6.0] if platform == "car" else [])
        data["goal"], data["barriers"] = point[: len(data["goal"])], []
        barrier = parse_layout(data).arena
        assert float(barrier.h(np.array(point, float))) > 0.0  # inside the arena
    else:
        data["barriers"] = [{"kind": kind, **entry}]
        barrier = parse_layout(data).static[0]
        assert float(barrier.h(np.array(point, float))) < 0.0  # inside the keep-out
    assert type(barrier) is cls


def test_the_docs_example_loads_and_both_shipped_layouts_load():
    text = (ROOT / "docs" / "layouts.md").read_text()
    example = json.loads(re.search(r"```json\n(.*?)```", text, re.S).group(1))
    assert parse_layout(example, source="docs").name == "depot-yard"
    assert {"car_park", "urban_block"} <= set(LAYOUTS)
    park = load_layout("car_park")
    assert park.platform == "car" and park.name == "car-park"
    assert isinstance(park.arena, KeepInPolygon)
    assert len(park.static) == len(shipped_layout("car_park").static) == 96
    assert load_layout("urban_block").platform == "quadrotor"


def test_the_shipped_layouts_are_package_data():
    # every shipped file matches a package-data pattern of pyproject.toml, so a wheel (pip
    # install .) holds it; test_packaging builds one (the slow test below reads it)
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = config["package-data"]["fmpc_shield"]
    for file in LAYOUTS.values():
        assert any(fnmatch.fnmatch(f"layouts/{file}", pattern) for pattern in patterns), file


@pytest.mark.slow
def test_a_wheel_holds_the_shipped_layouts(tmp_path):
    from test_packaging import build_wheel, clean_copy

    wheel = build_wheel(clean_copy(tmp_path / "src"), tmp_path / "dist")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    for file in LAYOUTS.values():
        assert f"fmpc_shield/layouts/{file}" in names


def test_a_yaml_layout_loads_as_its_json_does(tmp_path):
    yaml = pytest.importorskip("yaml")
    path = tmp_path / "yard.yaml"
    path.write_text(yaml.safe_dump(yard()))
    a, b = load_layout(path), load_layout(write(tmp_path, yard()))
    assert len(a.static) == len(b.static)
    for p, q in zip(a.static, b.static, strict=True):
        np.testing.assert_array_equal(
            getattr(p, "vertices", p.center), getattr(q, "vertices", q.center)
        )


def test_a_yaml_layout_without_pyyaml_says_to_install_it(tmp_path, monkeypatch):
    real = builtins.__import__

    def no_yaml(name, *args, **kwargs):
        if name == "yaml":
            raise ImportError("No module named 'yaml'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_yaml)
    path = tmp_path / "yard.yml"
    path.write_text("format: 1\n")
    with pytest.raises(InvalidArgumentError, match=r"needs PyYAML.*pip install pyyaml"):
        load_layout(path)


# ------------------------------------------------------------------------------ refusals


def _set(data, path, value):
    """``data`` with the entry at ``path`` (keys and indices) set to ``value``, or deleted when
    ``value`` is ``...``."""
    out = copy.deepcopy(data)
    target = out
    for key in path[:-1]:
        target = target[key]
    if value is ...:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return out


REFUSED = [
    # the top level
    (lambda: [1, 2], r"the layout: must be an object"),
    (lambda: _set(yard(), ["colour"], "red"), r"the layout: unknown key\(s\) \['colour'\]"),
    (lambda: _set(yard(), ["goal"], ...), r"goal: missing: a layout needs"),
    (lambda: _set(yard(), ["format"], 2), r"format: must be 1"),
    (lambda: _set(yard(), ["format"], True), r"format: must be 1"),
    (lambda: _set(yard(), ["platform"], ["car"]), r"platform: must be one of"),
    (lambda: _set(yard(), ["barriers", 2, "kind"], ["circle"]),
     r"barriers\[2\].kind: unknown kind \['circle'\]"),
    (lambda: _set(yard(), ["platform"], "boat"),
     r"platform: must be one of \['car', 'quadrotor'\]"),
    (lambda: _set(yard(), ["name"], 7), r"name: must be a non-empty string"),
    (lambda: _set(yard(), ["start"], [1, 2, 3]), r"start: must be a list of 4 numbers"),
    (lambda: _set(yard(), ["start", 2], "east"), r"start\[2\]: must be a finite number"),
    (lambda: _set(drone(), ["start"], [1, 2]),
     r"start: must be a list of 9 numbers \(or a position"),
    (lambda: _set(yard(), ["goal"], [1, 2, 3]), r"goal: must be a list of 2 numbers"),
    # the arena
    (lambda: _set(yard(), ["arena"], {"kind": "circle", "center": [0, 0], "radius": 9}),
     r"arena.kind: a circle cannot stand here; it must be one of \['keep_in_box'"),
    (lambda: _set(yard(), ["arena", "kind"], "keep_in_torus"),
     r"arena.kind: unknown kind 'keep_in_torus'"),
    (lambda: _set(yard(), ["arena", "vertices"], [[0, 0], [1, 1]]),
     r"arena.vertices: must be a list of at least 3 \[x, y\] points"),
    # barriers
    (lambda: _set(yard(), ["barriers"], {"kind": "circle"}), r"barriers: must be a list"),
    (lambda: _set(yard(), ["barriers", 0], 5), r"barriers\[0\]: must be an object"),
    (lambda: _set(yard(), ["barriers", 3, "pieces", 0, "size"], [20, 1, 1]),
     r"barriers\[3\].pieces\[0\].size: must be a list of 2 numbers"),
    (lambda: _set(yard(), ["barriers", 0, "size"], [12.2]),
     r"barriers\[0\].size: must be a list of 2"),
    (lambda: _set(yard(), ["barriers", 0, "size", 1], -2.44),
     r"barriers\[0\].size\[1\]: must be > 0"),
    (lambda: _set(yard(), ["barriers", 0, "colour"], "red"),
     r"barriers\[0\]: unknown key\(s\) \['colour'\]; a box takes \['angle', 'center', 'size'\]"),
    (lambda: _set(yard(), ["barriers", 2, "radius"], ...),
     r"barriers\[2\].radius: missing: a circle needs \['center', 'radius'\]"),
    (lambda: _set(yard(), ["barriers", 2, "radius"], 0), r"barriers\[2\].radius: must be > 0"),
    (lambda: _set(yard(), ["barriers", 2, "center", 0], True),
     r"barriers\[2\].center\[0\]: must be a finite"),
    (lambda: _set(yard(), ["barriers", 2, "kind"], "sphere"),
     r"barriers\[2\].kind: unknown kind 'sphere' \(a quadrotor kind\); the car takes"),
    (lambda: _set(yard(), ["barriers", 2, "kind"], "blob"),
     r"barriers\[2\].kind: unknown kind 'blob'"),
    (lambda: _set(yard(), ["barriers", 2, "kind"], None), r"barriers\[2\].kind: unknown kind None"),
    (lambda: _set(yard(), ["barriers", 1],
                  {"kind": "keep_in_polygon", "vertices": [[0, 0], [1, 0], [0, 1]]}),
     r"barriers\[1\].kind: a keep_in_polygon cannot stand here"),
    (lambda: _set(yard(), ["barriers", 1, "vertices"], [[0, 0], [4, 0], [1, 1], [0, 4]]),
     r"barriers\[1\]: ConvexPolygon: the vertices must outline a convex polygon"),
    (lambda: _set(yard(), ["barriers", 3, "motion"], {"end": [0, 0], "period": 1}),
     r"barriers\[3\].motion: a union cannot move"),
    (lambda: _set(yard(), ["barriers", 3, "pieces"], []),
     r"barriers\[3\].pieces: must be a non-empty list"),
    (lambda: _set(yard(), ["barriers", 3, "pieces", 0], {"kind": "union", "pieces": []}),
     r"barriers\[3\].pieces\[0\].kind: a union cannot stand here"),
    (lambda: _set(yard(), ["barriers", 4, "motion", "period"], -1.0),
     r"barriers\[4\].motion.period: must be > 0"),
    (lambda: _set(yard(), ["barriers", 4, "motion", "end"], [1, 2, 3]),
     r"barriers\[4\].motion.end: must be a list of 2 numbers"),
    (lambda: _set(yard(), ["barriers", 4, "motion", "speed"], 2),
     r"barriers\[4\].motion: unknown key\(s\) \['speed'\]; "
     r"a motion takes \['end', 'period', 'phase'\]"),
    (lambda: _set(yard(), ["barriers", 4, "motion", "end"], ...),
     r"barriers\[4\].motion.end: missing"),
    (lambda: _set(drone(), ["barriers", 0, "size"], [6, 4]),
     r"barriers\[0\].size: must be a list of 3"),
    (lambda: _set(drone(), ["barriers", 1, "kind"], "circle"),
     r"unknown kind 'circle' \(a car kind\)"),
]  # fmt: skip


@pytest.mark.parametrize("data, message", REFUSED)
def test_every_refusal_names_the_source_the_place_and_the_rule(tmp_path, data, message):
    path = write(tmp_path, data())
    with pytest.raises(InvalidArgumentError, match=message) as caught:
        load_layout(path)
    assert str(caught.value).startswith(f"{path}: ")


def test_files_that_cannot_be_read_are_refused_by_name(tmp_path):
    with pytest.raises(InvalidArgumentError, match=r"must end in .json, .yaml or .yml"):
        load_layout(tmp_path / "yard.txt")
    with pytest.raises(InvalidArgumentError, match=r"missing.json: cannot read the layout file"):
        load_layout(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"format": 1,\n "platform": }')
    with pytest.raises(InvalidArgumentError, match=r"bad.json: not valid JSON .*line 2"):
        load_layout(tmp_path / "bad.json")
    with pytest.raises(InvalidArgumentError, match=r"no shipped layout 'car_parc'; the shipped"):
        shipped_layout("car_parc")


# -------------------------------------------------------------------------- the envs


def test_scene_file_runs_the_layout_in_the_car_env(tmp_path):
    layout = load_layout("car_park")
    env = AckermannBarrierEnv(config={"scene_file": "car_park"})
    for seed in (0, 1):  # every episode runs the layout's scene
        env.reset(seed=seed)
        assert env.scene.arena is not None and len(env.scene.static) == len(layout.static)
        np.testing.assert_array_equal(env.state, layout.start)
        np.testing.assert_array_equal(env.goal, layout.goal)
    path = write(tmp_path, yard())
    env = AckermannBarrierEnv(config={"scene_file": path})  # a path (PathLike) too
    assert len(env.reset(seed=0)[0]) == env.observation_space.shape[0]
    assert len(env.scene.moving) == 1


def test_scene_file_runs_the_layout_in_the_quadrotor_env(tmp_path):
    env = QuadrotorBarrierEnv(config={"scene_file": "urban_block"})
    env.reset(seed=0)
    layout = load_layout("urban_block")
    np.testing.assert_array_equal(env.state, layout.start)
    assert len(env.scene.static) == len(layout.static)
    env = QuadrotorBarrierEnv(scene_file=str(write(tmp_path, drone())))
    env.reset(seed=0)
    assert env.state[3:6].tolist() == [0.0, 0.0, 0.0]  # hover


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: AckermannBarrierEnv(scene_file="urban_block"),
         r"is a layout for the quadrotor \(its platform\), not for the car"),
        (lambda: QuadrotorBarrierEnv(scene_file="car_park"),
         r"is a layout for the car \(its platform\), not for the quadrotor"),
        (lambda: AckermannBarrierEnv(scene_file="car_park", scenario="paper"),
         r"config\['scene_file'\] = 'car_park' and config\['scenario'\] = 'paper' each fix"),
        (lambda: AckermannBarrierEnv(scene_file="car_park", moving=True),
         r"fixes the scene .*cannot be combined with moving=True or appear=True"),
        (lambda: QuadrotorBarrierEnv(scene_file="urban_block", appear=True),
         r"fixes the scene .*cannot be combined with moving=True or appear=True"),
        (lambda: AckermannBarrierEnv(scene_file="car_parc"),
         r"car_parc: neither a shipped layout \(one of \['car_park', "),
    ],
)  # fmt: skip
def test_scene_file_refuses_what_contradicts_it(make, message):
    with pytest.raises(InvalidArgumentError, match=message):
        make()


def test_scene_file_must_be_a_path_or_a_name():
    with pytest.raises(TypeError, match=r"EnvConfig.scene_file must be None, a path"):
        AckermannBarrierEnv(scene_file=3)


@pytest.mark.parametrize(
    "start, message",
    [
        ([40.0, 20.0, 0.0, 6.0], r"the start x0\[:2\] = \[40.0, 20.0\] lies inside barrier 0"),
        ([12.0, 45.0, 0.0, 1.0], r"the start speed x0\[3\] must lie in the car's speed range"),
        ([0.5, 45.0, np.pi, 12.0], r"is not certified"),  # at the wall, driving into it
    ],
)
def test_a_layout_start_is_checked_at_construction(tmp_path, start, message):
    path = write(tmp_path, _set(yard(), ["start"], start))
    with pytest.raises(InvalidArgumentError, match=message):
        AckermannBarrierEnv(config={"scene_file": path})


def test_a_given_scene_still_overrides_the_layout():
    env = AckermannBarrierEnv(config={"scene_file": "car_park"})
    drawn = AckermannBarrierEnv().scene  # a random scene
    env.reset(options={"scene": drawn})
    assert env.scene is drawn
    env.reset()  # and the next episode runs the layout again
    assert len(env.scene.static) == len(load_layout("car_park").static)


@pytest.mark.parametrize(
    ("env_id", "layout", "steps"),
    [
        (SHIELDED_ENV_ID, "car_park", 500),
        # 148 m across the block at the nominal's 2 m/s cruise: longer than the random scenes'
        # 500 steps, so the episode is given 2,400 (120 s)
        (QUADROTOR_SHIELDED_ENV_ID, "urban_block", 2400),
    ],
)
def test_the_shield_reaches_each_shipped_layouts_goal_with_the_nominal_policy(
    env_id, layout, steps
):
    env = gym.make(env_id, config={"scene_file": layout}, max_episode_steps=steps)
    env.reset(seed=0)
    plant = env.unwrapped
    costs, info = 0.0, {}
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(goal_seeking_action(plant.model, plant))
        costs += info["cost"]
        if terminated or truncated:
            break
    assert info["is_success"]
    assert costs == 0.0 and info["uncertified_steps"] == 0


@pytest.mark.parametrize(
    ("env_id", "layout"),
    [
        (ENV_ID, "car_park"),
        (SHIELDED_ENV_ID, "car_park"),
        (QUADROTOR_ENV_ID, "urban_block"),
        (QUADROTOR_SHIELDED_ENV_ID, "urban_block"),
    ],
)
def test_the_shipped_layouts_ids_pass_the_checkers(env_id, layout):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        config = {"scene_file": layout}
        check_env(gym.make(env_id, config=config), skip_render_check=True)
        sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
        sb3.check_env(gym.make(env_id, config=config), warn=False)
