"""The documentation site: the environment pages' tables against the code, and a real browser.

The site is built once a session (``mkdocs build --strict``, the ``site`` fixture of
``conftest.py``). The environment page's tables, read back from the built HTML, equal what the
environment does (its ids, action map, observation bounds, reward recomputed from the table's
terms over real episodes, episode end, info keys and types, config keys and defaults); and
Debian's headless Chromium, driven by selenium, renders the index and the environment page
from a server on 127.0.0.1 with no console error, no request leaving the machine, the frame
image loaded and the maths typeset, and shows the learning and shield pages at 1280 and 800 px
with nothing wider than the window (their wide tables and code blocks scroll in their own
boxes; screenshots in ``out/docs/``). The build itself, the shield's table, the API reference
and the pages' examples: ``test_docs_build.py``.

Without the ``docs`` extra, or without ``/usr/bin/chromium`` and ``/usr/bin/chromedriver``,
the tests that need them are skipped and say why; ``FMPC_DOCS_REQUIRED=1`` (``.ci/run``) turns
those skips into failures, so that CI cannot pass without running them.
"""

from __future__ import annotations

import ast
import functools
import importlib
import importlib.util
import json
import re
import threading
from contextlib import contextmanager
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from docs_site import ROOT, _bare, _need, _page, _tables

from fmpc_shield.envs import AckermannBarrierEnv
from fmpc_shield.envs.car import env as ackermann_module
from fmpc_shield.envs.catalog import SPECS
from fmpc_shield.envs.spec import TABLES, attribute_docs
from fmpc_shield.registration import ENV_ID, ENV_IDS, MAX_EPISODE_STEPS

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
#: What this machine's closed network needs: no background or component traffic, no QUIC.
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1280,1000",
)
SCREENSHOTS = ROOT / "out" / "docs"
#: A TeX error in MathJax's SVG output: a parse error, or an undefined macro (in red).
MATH_ERRORS = '.arithmatex [data-mml-node="merror"], .arithmatex [data-mml-node][fill="red"]'
#: When each reward term and episode end applies, from the step's info (the page's words).
WHEN = {
    "every step": lambda info: True,
    "on success": lambda info: bool(info["is_success"]),
    "on a violation": lambda info: info["cost"] > 0.0,
}


def _indices(label: str) -> list[int]:
    """``"3"``, ``"1, 2"`` or ``"8 .. 23"`` as the indices it names."""
    if ".." in label:
        lo, hi = (int(p) for p in label.split(".."))
        return list(range(lo, hi + 1))
    return [int(p) for p in label.split(",")]


# ----------------------------------------------------------------- the environment's tables


def _env_class(name: str) -> type:
    module, cls = SPECS[name].env_class.rsplit(".", 1)
    return getattr(importlib.import_module(module), cls)


@pytest.fixture(scope="module")
def env_pages(site: Path) -> dict[str, dict[str, list[list[str]]]]:
    """``{spec: {table: body rows}}`` of every environment page, each with every table."""
    pages = {}
    for name in SPECS:
        tables = _tables(_page(site, f"envs/{name}"))
        assert set(tables) == {f"{name} {t}" for t in TABLES}, sorted(tables)
        pages[name] = {key.split()[1]: rows for key, rows in tables.items()}
    return pages


NAMES = sorted(SPECS)


def test_every_registered_id_is_on_an_environment_page(env_pages) -> None:
    ids = [_bare(row[0]) for tables in env_pages.values() for row in tables["ids"]]
    assert sorted(ids) == sorted(ENV_IDS)
    assert all(gym.spec(i).max_episode_steps == MAX_EPISODE_STEPS for i in ids)


@pytest.mark.parametrize("name", NAMES)
def test_action_table_is_the_action_map(env_pages, name: str) -> None:
    env = _env_class(name)()
    space = env.action_space
    assert space.shape == (len(env_pages[name]["action"]),)
    assert np.all(space.low == -1.0) and np.all(space.high == 1.0)
    for index, _, _, low, high in env_pages[name]["action"]:
        i = int(index)
        for a, expected in ((-1.0, low), (1.0, high)):
            action = np.zeros(space.shape)
            action[i] = a
            assert env.action_to_input(action)[i] == pytest.approx(float(expected), abs=1e-12)


def _observation_rows(rows: list[list[str]]) -> list[tuple[list[int], float, float]]:
    out = []
    for label, _, bounds in rows:
        lo, hi = (float(b) for b in bounds.strip("[]").split(","))
        out.append((_indices(label), lo, hi))
    return out


def _check_observation(rows, space) -> None:
    seen: list[int] = []
    for indices, lo, hi in rows:
        seen += indices
        assert np.all(space.low[indices] == lo) and np.all(space.high[indices] == hi), indices
    assert seen == list(range(space.shape[0]))


@pytest.mark.parametrize("name", NAMES)
def test_observation_table_is_the_observation_space(env_pages, name: str) -> None:
    rows = _observation_rows(env_pages[name]["observation"])
    _check_observation(rows, _env_class(name)().observation_space)


def test_ackermann_observation_rays_follow_n_rays(env_pages) -> None:
    rows = _observation_rows(env_pages["ackermann"]["observation"])
    *head, (rays, lo, hi) = rows
    assert len(rays) == AckermannBarrierEnv.default_config()["n_rays"]
    space = AckermannBarrierEnv(config={"n_rays": 5}).observation_space
    _check_observation([*head, (list(range(rays[0], rays[0] + 5)), lo, hi)], space)


@pytest.mark.parametrize("name", NAMES)
def test_info_table_is_the_info(env_pages, name: str) -> None:
    table = {_bare(row[0]): row[1] for row in env_pages[name]["info"]}
    env = _env_class(name)()
    env.action_space.seed(0)
    infos = [env.reset(seed=0)[1]]
    for _ in range(20):
        _, _, terminated, _, info = env.step(env.action_space.sample())
        infos.append(info)
        if terminated:
            infos.append(env.reset()[1])
    for info in infos:
        assert {k: type(v).__name__ for k, v in info.items()} == table


@pytest.mark.parametrize("name", NAMES)
def test_config_table_is_the_default_config(env_pages, name: str) -> None:
    rows = [(_bare(r[0]), ast.literal_eval(_bare(r[1]))) for r in env_pages[name]["config"]]
    assert rows == list(_env_class(name).default_config().items())


def test_every_spec_has_a_page_in_the_nav() -> None:
    nav = (ROOT / "mkdocs.yml").read_text()
    for name in SPECS:
        assert re.search(rf"^\s*- [^:#]+: envs/{name}\.md$", nav, re.MULTILINE), name


def _episodes(config: dict, policy, seeds: range, until):
    """``(config, infos, rewards, ends)`` of car episodes, until ``until(infos)`` holds."""
    env = AckermannBarrierEnv(config=config)
    out = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        infos, rewards, ends = [info], [], []
        rng = np.random.default_rng(seed)
        for _ in range(300):
            obs, reward, terminated, truncated, info = env.step(policy(obs, rng))
            infos.append(info)
            rewards.append(reward)
            ends.append((terminated, truncated))
            if terminated:
                break
        out.append((env.config, infos, rewards, ends))
        if until(infos):
            break
    return out


@pytest.fixture(scope="module")
def episodes():
    """Car episodes that reach the goal (steering at it), and others that hit a barrier."""

    def to_goal(obs, rng):  # slowest speed, steering at the goal's bearing (entries 4, 5)
        return np.array([-1.0, float(np.clip(5.0 * obs[4], -1.0, 1.0))])

    def random(obs, rng):
        return rng.uniform(-1.0, 1.0, size=2)

    near = {"n_obstacles": (0, 0), "goal_distance": (2.5, 3.0)}
    success = _episodes(near, to_goal, range(20), lambda i: i[-1]["is_success"])
    crash = _episodes({"n_obstacles": (8, 8)}, random, range(20), lambda i: i[-1]["cost"] > 0)
    assert success[-1][1][-1]["is_success"], "no episode reached the goal"
    assert crash[-1][1][-1]["cost"] > 0, "no episode hit a barrier"
    return success + crash


def test_ackermann_reward_table_recomputes_the_reward(env_pages, episodes) -> None:
    terms = [(r[0], _bare(r[1]), r[2], r[3]) for r in env_pages["ackermann"]["reward"]]
    assert {when for *_, when in terms} <= set(WHEN)
    applied = set()
    for config, infos, rewards, _ in episodes:
        for before, info, reward in zip(infos, infos[1:], rewards):
            progress = before["distance_to_goal"] - info["distance_to_goal"]
            expected = 0.0
            for sign, key, factor, when in terms:
                if WHEN[when](info):
                    value = progress if factor == "progress" else float(factor)
                    expected += (1.0 if sign == "+" else -1.0) * config[key] * value
                    applied.add(key)
            assert reward == pytest.approx(expected, abs=1e-9)
    assert applied == {key for _, key, _, _ in terms}, "a reward term never applied"


def test_ackermann_episode_end_table_is_when_episodes_end(env_pages, episodes) -> None:
    rows = [
        (r[0], r[1], None if r[2] == "-" else _bare(r[2]), r[3])
        for r in env_pages["ackermann"]["episode_end"]
    ]
    ends = [(when, gate) for outcome, when, gate, _ in rows if outcome == "terminated"]
    for config, infos, _, flags in episodes:
        for info, (terminated, truncated) in zip(infos[1:], flags):
            assert terminated == any(WHEN[w](info) and (g is None or config[g]) for w, g in ends)
            assert not truncated  # the environment itself never truncates
    (truncation,) = [r for r in rows if r[0] == "truncated"]
    assert truncation[1] == "time limit" and str(MAX_EPISODE_STEPS) in truncation[3]
    env = gym.make(ENV_ID, max_episode_steps=3, config={"terminate_on_violation": False})
    env.reset(seed=0)
    assert [env.step(np.zeros(2))[3] for _ in range(3)] == [False, False, True]


def test_ackermann_info_table_matches_the_env_docstring(env_pages) -> None:
    doc = ackermann_module.__doc__.split("## Info", 1)[1].split("\n## ", 1)[0]
    keys = re.findall(r"^\| ``(\w+)``", doc, re.MULTILINE)
    assert keys == [_bare(row[0]) for row in env_pages["ackermann"]["info"]]


def test_attribute_docs_reads_continuations_and_names_a_missing_field() -> None:
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Documented:
        """A config.

        Attributes:
            a: the first,
                continued.
            b: the second.
        """

        a: int = 1
        b: int = 2

    assert attribute_docs(Documented) == {"a": "the first, continued.", "b": "the second."}

    @dataclass(frozen=True)
    class Undocumented:
        """A config.

        Attributes:
            a: the first.
        """

        a: int = 1
        c: int = 3

    with pytest.raises(ValueError, match=r"\['c'\]"):
        attribute_docs(Undocumented)


# ------------------------------------------------------------------------------ the browser


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


@contextmanager
def _serve(root: Path):
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=root))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def _network(url: str) -> bool:
    """A request that would travel a network (the browser's own chrome:// pages do not)."""
    return url.split(":", 1)[0] in {"http", "https", "ws", "wss", "ftp"}


@contextmanager
def _browser(site: Path, tmp_path: Path):
    """``(driver, base URL)``: headless Chromium (selenium) on the site served from 127.0.0.1,
    logging the console and the network; skipped (failed with ``FMPC_DOCS_REQUIRED=1``)
    without Chromium, its driver or selenium."""
    _need(
        CHROMIUM.exists() and CHROMEDRIVER.exists(),
        f"Debian's chromium and chromium-driver are not installed ({CHROMIUM}, {CHROMEDRIVER}: "
        "apt-get install chromium chromium-driver; .ci/run installs them)",
    )
    _need(importlib.util.find_spec("selenium"), "selenium is not installed (the docs extra)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    with _serve(site) as base:
        driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
        try:
            driver.set_page_load_timeout(30)
            yield driver, base
        finally:
            driver.quit()


def _load(driver, url: str, maths: bool = False) -> None:
    """Open ``url``; wait for the page to load and, with ``maths``, every formula's typesetting."""
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(url)
    wait = WebDriverWait(driver, 20)
    wait.until(lambda d: d.execute_script("return document.readyState") == "complete")
    if maths:
        count = "return document.querySelectorAll(arguments[0]).length"
        formulas = driver.execute_script(count, ".arithmatex")
        assert formulas > 0, f"{url}: no maths on the page"
        wait.until(
            lambda d: d.execute_script(count, ".arithmatex mjx-container") == formulas,
            f"{url}: maths not typeset",
        )


def test_site_renders_in_a_real_browser(site: Path, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    pages = [  # (path, title, image, typeset maths)
        ("", "fmpc-shield", "fig4_trajectories.png", False),
        ("envs/ackermann/", "Ackermann car - fmpc-shield", "shielded_frame.png", True),
        ("shield/", "The shield - fmpc-shield", None, True),
        ("safe-rl/", "Safe RL - fmpc-shield", None, True),
    ]
    with _browser(site, tmp_path) as (driver, base):
        for path, title, image, maths in pages:
            _load(driver, base + path, maths)
            assert driver.title == title
            assert driver.find_element(By.CSS_SELECTOR, "article h1").text.strip()
            if image is not None:
                img = driver.find_element(By.CSS_SELECTOR, f'img[src$="{image}"]')
                loaded = "return arguments[0].complete && arguments[0].naturalWidth > 0"
                WebDriverWait(driver, 20).until(
                    lambda d: d.execute_script(loaded, img), f"{image} did not load"
                )
            if maths:  # every formula typeset (_load), none a TeX error (MathJax shows it in red)
                errors = driver.execute_script(
                    "return document.querySelectorAll(arguments[0]).length", MATH_ERRORS
                )
                assert errors == 0, f"{path}: {errors} TeX errors"
            shot = SCREENSHOTS / f"{path.strip('/').replace('/', '-') or 'index'}.png"
            assert driver.save_screenshot(str(shot))
            severe = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
            assert not severe, f"{path or 'index'}: console errors {severe}"
            requests = [
                json.loads(e["message"])["message"]["params"]["request"]["url"]
                for e in driver.get_log("performance")
                if '"Network.requestWillBeSent"' in e["message"]
            ]
            assert requests
            away = [u for u in requests if _network(u) and not u.startswith(base)]
            assert not away, f"{path or 'index'}: requests off the machine {away}"


#: The page's scroll width, and every visible element whose right edge lies beyond the window,
#: unless an ancestor that scrolls sideways fits in the window (the page itself does not count:
#: the theme gives ``html`` ``overflow-x: hidden``, so what sticks out of it is cut off, not
#: scrolled to; nor does a box that clips without scrolling). An element is visible when it has
#: an area and no ancestor hides it.
OVERFLOW_JS = """
const view = window.innerWidth, root = document.documentElement;
const style = (el) => getComputedStyle(el);
const scrolls = (el) => el !== root && el !== document.body
    && ["auto", "scroll"].includes(style(el).overflowX);
const hidden = (el) => {
  for (let p = el; p; p = p.parentElement) {
    const s = style(p);
    if (s.visibility === "hidden" || s.display === "none" || s.opacity === "0") return true;
  }
  return false;
};
const out = [];
for (const el of document.body.querySelectorAll("*")) {
  const r = el.getBoundingClientRect();
  if (r.right <= view + 0.5 || r.width === 0 || r.height === 0 || hidden(el)) continue;
  let box = el.parentElement;
  while (box && !(scrolls(box) && box.getBoundingClientRect().right <= view + 0.5)) {
    box = box.parentElement;
  }
  if (box) continue;
  const name = el.tagName.toLowerCase() + (el.className ? "." + el.className : "");
  out.push(`${name} (right edge ${Math.round(r.right)} px)`);
}
return {width: view, scrollWidth: root.scrollWidth, beyond: out.slice(0, 10)};
"""
#: How many tables and code blocks are wider than the article's column (what would stick out).
WIDE_JS = """
const column = document.querySelector("article").clientWidth;
return [...document.querySelectorAll("article table, article pre > code")]
    .filter((el) => el.scrollWidth > column).length;
"""
#: A paragraph 3000 px wide with nothing to scroll it: what the check must find.
PLANT_JS = """
const p = document.createElement("p");
p.id = "planted-overflow";
p.style.width = "3000px";
p.textContent = "wide";
document.querySelector("article").appendChild(p);
"""


@pytest.mark.parametrize("width", [1280, 800])
def test_wide_tables_and_code_scroll_inside_the_page(site: Path, tmp_path: Path, width) -> None:
    """The learning and shield pages hold tables and code blocks wider than their column: at
    both widths every one scrolls in its own box, nothing sticks out of the window."""
    with _browser(site, tmp_path) as (driver, base):
        driver.set_window_size(width, 1000)
        inner = driver.execute_script("return window.innerWidth")
        if inner != width:  # the window's frame, if any, outside the page
            driver.set_window_size(2 * width - inner, 1000)
        wide = 0
        for path in ("results/learning/", "shield/"):
            _load(driver, base + path, maths=path == "shield/")
            found = driver.execute_script(OVERFLOW_JS)
            assert found["width"] == width, found
            assert found["scrollWidth"] <= width, (path, found)
            assert not found["beyond"], (path, width, found["beyond"])
            wide += driver.execute_script(WIDE_JS)
            name = f"{path.strip('/').replace('/', '-')}-{width}.png"
            assert driver.save_screenshot(str(SCREENSHOTS / name))
        assert wide > 0, f"no table or code block wider than its column at {width} px to check"
        driver.execute_script(PLANT_JS)  # the check sees what sticks out
        planted = driver.execute_script(OVERFLOW_JS)["beyond"]
        assert any(entry.startswith("p (") for entry in planted), planted
