"""The dashboard in a real browser: Debian's Chromium driven by Playwright, against a dashboard
process fed by a real small trained campaign (real Redis, worker and trainer processes).

The campaign: 6 logistics scenes of three objects in two batches of 3, two variants each, 5
plans per variant, so the trainer evaluates two batches (two points of the learning curve).
The page is opened before any work starts, so the live test sees the curve grow from nothing.
Set ``MENTALSIM_SCREENSHOTS=docs`` to write the README's screenshots to ``docs/``.

The night's history (issue 17, item 3) needs no worker either: a campaign of 25 scenes whose
jobs ran through :func:`mentalsim.factory.jobs.execute_job` (one fails on its unknown object type),
and workers' state changes recorded by :func:`mentalsim.factory.jobs.record_worker`, the function
the worker's heartbeat calls.

The 3-D replay's tests need no campaign run: one stored scene (the stacked
``examples/logistics_scene.json``) in a database with the shipped champions.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from sqlalchemy import func, select

from factory_support import (
    WorkerProcess,
    factory_env,
    free_port,
    fresh_database,
    redis_server,
    wait_for,
)
from mentalsim.factory.storage import (
    Evaluation,
    Job,
    Model,
    Sample,
    Scene,
    Variant,
    Worker,
    make_engine,
    make_sessions,
)

pytestmark = pytest.mark.browser  # Chromium against the dashboard

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "mentalsim.app.cli.main"]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--enable-unsafe-swiftshader",  # WebGL in software: the 3-D replay
]  # fmt: skip
LAPTOP = {"width": 1440, "height": 900}
SCENES, BATCH, VARIANTS, REPETITIONS = 6, 3, 2, 5
OBJECTS = 3  # dhl_box, barrel, detergent_bottle
STATIC = ROOT / "services" / "dashboard" / "mentalsim_dashboard" / "static"


def test_the_best_fit_line_is_the_least_squares_line_of_the_medians():
    from mentalsim.factory.overview import best_fit_line

    line = best_fit_line([2, 4, 6, 8], [0.1, 0.3, 0.4, 0.6])
    assert line["slope"] == pytest.approx(0.08) and line["intercept"] == pytest.approx(-0.05)
    assert (line["x0"], line["x1"]) == (2, 8)
    assert line["y1"] == pytest.approx(0.08 * 8 - 0.05)
    skipped = best_fit_line([2, 4, 6], [0.2, None, 0.6])  # an evaluation without a median
    assert skipped["slope"] == pytest.approx(0.1)
    assert best_fit_line([2], [0.5]) is None
    assert best_fit_line([2, 2], [0.5, 0.7]) is None  # one x: no line is defined
    assert best_fit_line([], []) is None


def test_the_vendored_files_match_their_recorded_checksums():
    import hashlib
    import re

    record = (STATIC / "vendor" / "VENDORED.md").read_text()
    files = re.findall(r"SHA-256 of `([^`]+)` `([0-9a-f]{64})`", record)
    assert files  # the record names the files it vouches for
    for name, digest in files:
        assert hashlib.sha256((STATIC / "vendor" / name).read_bytes()).hexdigest() == digest
    vendored = {p.name for p in (STATIC / "vendor").iterdir()} - {"VENDORED.md"}
    assert vendored == {name for name, _ in files}  # nothing copied without a record
    integrity = re.findall(r"integrity `sha512-([A-Za-z0-9+/]{86}==)`", record)
    assert len(integrity) == 2  # chart.js and three: each tarball's sha512
    page = (STATIC / "index.html").read_text()
    scripts = re.findall(r'src="([^"]+)"', page)
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page, re.S)[1])
    modules = list(imports["imports"].values())
    assert imports["imports"]["three"] == "/static/vendor/three.module.js"
    assert scripts and all(s.startswith("/static/") for s in scripts + modules)  # no CDN


def test_up_opens_a_browser_only_at_a_terminal_with_a_display(monkeypatch):
    import webbrowser

    from mentalsim.app import embedded

    opened = []
    monkeypatch.setattr(webbrowser, "open", lambda url: opened.append(url) or True)
    monkeypatch.setattr(webbrowser, "get", lambda: object())
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(sys.stdout, "isatty", lambda: False)
    assert not embedded.open_browser("http://127.0.0.1:8001")  # a script or CI: no browser
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    monkeypatch.delenv("DISPLAY")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert not embedded.open_browser("http://127.0.0.1:8001")  # a terminal over ssh
    monkeypatch.setenv("DISPLAY", ":0")
    assert embedded.open_browser("http://127.0.0.1:8001")
    assert opened == ["http://127.0.0.1:8001"]


def _browser_or_skip():
    """Playwright and Chromium, or a skip with how to install them; in CI they must exist."""
    missing = []
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing.append("the Python package playwright (pip install -e '.[test]')")
        sync_playwright = None
    if not Path(CHROMIUM).exists():
        missing.append(f"{CHROMIUM} (apt-get install -y chromium; scripts/test does it as root)")
    if missing:
        message = "browser tests need " + " and ".join(missing)
        if os.environ.get("CI", "").lower() in ("true", "1", "yes"):
            pytest.fail(message)
        pytest.skip(message)
    return sync_playwright


@pytest.fixture(scope="module")
def browser():
    sync_playwright = _browser_or_skip()
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


class Page:
    """A browser page that records console errors and every requested URL."""

    def __init__(self, browser, url: str):
        self.context = browser.new_context(viewport=LAPTOP)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.goto(url)

    def polled(self, at_least: int = 1) -> None:
        """Wait until the page has finished ``at_least`` polls of the server."""
        self.page.wait_for_function(
            f"window.mentalsimDashboard && window.mentalsimDashboard.polls >= {at_least}",
            timeout=20_000,
        )

    def number(self, script: str) -> int:
        return int(self.page.evaluate(script))

    def assert_clean(self) -> None:
        """No console error, and no request went anywhere but this machine."""
        assert self.errors == []
        hosts = {urlsplit(u).hostname for u in self.requests}
        assert hosts <= {"127.0.0.1", "localhost"}, hosts
        assert self.requests  # the recording works: the page itself was requested

    def close(self) -> None:
        self.context.close()


def _points_drawn(page: Page, dataset: int) -> int:
    """Elements Chart.js drew for a dataset of the learning curve (2 = the medians)."""
    return page.number(
        f"window.mentalsimDashboard.charts.curve.getDatasetMeta({dataset}).data.length"
    )


class Dashboard:
    """A ``mentalsim dashboard`` process on a free port, reading ``database_url``."""

    def __init__(self, env: dict[str, str], log: Path, refresh: str = "0.5"):
        self.port = free_port()
        self.env = dict(env, MENTALSIM_DASHBOARD_PORT=str(self.port))
        self.env["MENTALSIM_DASHBOARD_REFRESH"] = refresh
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(log, "ab")  # noqa: SIM115 - closed in stop()
        self.process = subprocess.Popen(
            [*CLI, "dashboard"], env=self.env, stdout=self.log, stderr=subprocess.STDOUT
        )
        wait_for(self._alive, 60, "the dashboard to answer")

    def _alive(self) -> bool:
        assert self.process.poll() is None, "the dashboard process exited"
        try:
            return httpx.get(f"{self.url}/api/healthz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=30)
        self.log.close()


class Campaign:
    """A small trained campaign with a dashboard; :meth:`start_work` starts planning it."""

    def __init__(self, stack: ExitStack, tmp: Path):
        self.tmp = tmp
        self.stack = stack
        server = stack.enter_context(redis_server(tmp / "redis"))
        self.database = stack.enter_context(fresh_database("sqlite", tmp))
        self.env = factory_env(self.database, server.url, tmp / "var")
        create = subprocess.run(
            [*CLI, "campaign", "create", "small", "--scenario", "logistics",
             "--types", "dhl_box,barrel,detergent_bottle", "--initial", str(BATCH),
             "--batch", str(BATCH), "--max-scenes", str(SCENES), "--variants", str(VARIANTS),
             "--repetitions", str(REPETITIONS)],
            env=self.env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert create.returncode == 0, create.stderr[-2000:]
        self.dashboard = Dashboard(self.env, tmp / "dashboard.log")
        stack.callback(self.dashboard.stop)
        self.engine = make_engine(self.database)
        stack.callback(self.engine.dispose)
        self.sessions = make_sessions(self.engine)
        self.started = False

    def start_work(self) -> None:
        if self.started:
            return
        self.started = True
        worker = WorkerProcess(self.env, self.tmp / "worker.log", concurrency=2)
        self.stack.callback(worker.stop)
        log = self.stack.enter_context(open(self.tmp / "trainer.log", "ab"))  # noqa: SIM115
        trainer = subprocess.Popen(
            [*CLI, "trainer"], env=self.env, stdout=log, stderr=subprocess.STDOUT
        )

        def stop_trainer():
            trainer.terminate()
            trainer.wait(timeout=30)

        self.stack.callback(stop_trainer)

    def count(self, model, *where) -> int:
        with self.sessions() as session:
            return session.scalar(select(func.count()).select_from(model).where(*where))

    def evaluations(self) -> int:
        return self.count(Evaluation)

    def finished(self) -> None:
        self.start_work()
        batches = SCENES // BATCH
        wait_for(lambda: self.evaluations() == batches, 240, "both batches to be evaluated")


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    with ExitStack() as stack:
        yield Campaign(stack, tmp_path_factory.mktemp("dashboard"))


@pytest.fixture
def finished(campaign):
    campaign.finished()
    return campaign


@pytest.fixture
def open_page(browser):
    pages = []

    def _open(url: str) -> Page:
        pages.append(Page(browser, url))
        return pages[-1]

    yield _open
    for page in pages:
        page.close()


STACKED = ROOT / "examples" / "logistics_scene.json"
BOTTOM_FIRST = ["box_bottom", "box_top", "bottle", "barrel"]  # loses box_top


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """A dashboard on a database holding the stacked scene as scene 0 of campaign 'stacked'."""
    from mentalsim.factory.jobs import CampaignSpec, enqueue_scenes, get_or_create_campaign
    from mentalsim.factory.storage import migrate
    from mentalsim.scene import load_scene

    tmp = tmp_path_factory.mktemp("replay")
    url = f"sqlite:///{tmp / 'replay.db'}"
    migrate(url)  # with the shipped champions, as a new installation has
    scene = load_scene(STACKED)
    spec = CampaignSpec("stacked", "logistics", [o.type.name for o in scene.objects], variants=1)
    engine = make_engine(url)
    with make_sessions(engine).begin() as session:
        enqueue_scenes(session, get_or_create_campaign(session, spec), [[scene]])
    engine.dispose()
    env = factory_env(url, f"redis://127.0.0.1:{free_port()}/0", tmp / "var")
    dashboard = Dashboard(env, tmp / "dashboard.log", refresh="3")  # the default polling
    yield dashboard
    dashboard.stop()


def _replay(url: str, body: dict) -> httpx.Response:
    return httpx.post(f"{url}/api/replay", json=body, timeout=30)


def test_a_replay_of_a_stored_scene_is_the_what_if_simulation_with_its_geometry(stored):
    import numpy as np

    from mentalsim.damage import execute
    from mentalsim.scene import parse_scene

    given = _replay(stored.url, {"campaign": "stacked", "scene_index": 0, "order": BOTTOM_FIRST})
    model = _replay(stored.url, {"campaign": "stacked", "scene_index": 0, "order": "model"})
    assert given.status_code == model.status_code == 200
    given, model = given.json(), model.json()
    run = execute(parse_scene(given["scene"]), BOTTOM_FIRST, rng=np.random.default_rng(0))
    assert (given["lost"], given["damage"]) == (run.lost, run.damage)
    assert given["lost"] == ["box_top"]
    assert model["strategy"] == "model" and model["lost"] == []
    assert given["replay"]["start"] == model["replay"]["start"]  # one scene, one noise draw
    shapes = {o["id"]: o["shape"] for o in given["geometry"]["objects"]}
    assert shapes == {"box_bottom": "box", "box_top": "box", "bottle": "cylinder",
                      "barrel": "cylinder"}  # fmt: skip
    assert len(given["geometry"]["statics"]) == 6  # floor, roof, three walls, ground
    assert given["steps"][0]["frames"]["gripper"]


def test_a_replay_names_what_is_wrong_with_its_request(stored):
    scene = json.loads(STACKED.read_text())
    mesh = dict(scene, objects=[{**scene["objects"][0], "shape": "mesh", "mesh": "/etc/passwd"}])
    for body, status, detail in (
        ({"scene": mesh}, 422, "objects[0].shape: a mesh is a file on the server"),
        ({"scene": dict(scene, scenario="/tmp/x.json")}, 422, "scene.scenario must be one of"),
        ({"scene": scene, "order": ["box_top"]}, 422, "missing 'box_bottom'"),
        ({"scene": scene, "order": "best"}, 422, "order must be a list of the scene's objects"),
        ({"campaign": "stacked", "scene_index": 7}, 404, "campaign 'stacked' has no scene 7"),
        ({"campaign": "stacked"}, 422, "give either scene, or campaign and scene_index"),
    ):
        response = _replay(stored.url, body)
        assert response.status_code == status, response.text
        assert detail in response.json()["detail"]


@pytest.mark.serial  # frames per second: wall time
def test_the_replay_plays_to_the_end_and_marks_the_lost_object(stored, open_page):
    # measured once the dashboard has loaded the champion: its first replay after a start
    # reads and loads it (about 0.3 s), later ones find it in memory
    warm = _replay(stored.url, {"scene": json.loads(STACKED.read_text()), "order": "model"})
    assert warm.status_code == 200
    page = open_page(f"{stored.url}/?campaign=stacked")
    page.page.wait_for_selector("#replay-scene option[value='0']", state="attached")
    page.page.select_option("#replay-left-order", "given")
    page.page.fill("#replay-left-given", ",".join(BOTTOM_FIRST))
    page.page.click("#replay-load")  # the right side: the champion model's order
    page.page.wait_for_function("window.mentalsimReplay.stats.readyMs !== null", timeout=20_000)
    stats = page.page.evaluate("window.mentalsimReplay.stats")
    page.page.click("#replay-play")
    page.page.wait_for_function("window.mentalsimReplay.stats.plays === 1", timeout=30_000)
    played = page.page.evaluate("window.mentalsimReplay.stats")
    print(
        f"replay: first frame {stats['firstFrameMs']:.0f} ms, both sides ready "
        f"{stats['readyMs']:.0f} ms after the click (answers {stats['answeredMs']}); "
        f"{played['fps']:.1f} fps "
        f"({played['renders']} renders in {played['playSeconds']:.2f} s, ending at "
        f"{played['pixelRatio']} canvas pixels per CSS pixel)"
    )
    # the 1 s and 30 fps are benchmark figures (docs/benchmarks.md, printed above):
    # here, bounds that only a replay that hangs or stutters misses, on a loaded slow machine
    assert stats["firstFrameMs"] <= stats["readyMs"] <= 5000
    assert played["fps"] >= 10
    assert page.page.get_attribute("#replay-left", "data-lost") == "box_top"
    assert page.page.inner_text("#replay-left .replay-lost-label") == "lost: box_top"
    assert page.page.is_hidden("#replay-right .replay-lost-label")
    colour = "window.mentalsimReplay.views.left.colourOf('box_top')"
    assert page.page.evaluate(colour) == "#c62828"  # red
    given = _replay(stored.url, {"campaign": "stacked", "scene_index": 0, "order": BOTTOM_FIRST})
    summary = page.page.inner_text("#replay-left .replay-summary")
    assert f"damage {given.json()['damage']:.3f}" in summary and "lost: box_top" in summary
    assert "lost: none" in page.page.inner_text("#replay-right .replay-summary")
    _replay_screenshot(page)
    page.page.select_option("#replay-left-order", "planner")  # the default pair
    page.page.click("#replay-load")
    page.page.wait_for_function("window.mentalsimReplay.stats.readyMs !== null", timeout=20_000)
    planned = page.page.evaluate("window.mentalsimReplay.stats")
    print(
        f"replay, planner (budget 1.5 s) vs model: first frame {planned['firstFrameMs']:.0f} ms, "
        f"both sides ready {planned['readyMs']:.0f} ms (answers {planned['answeredMs']})"
    )
    assert planned["firstFrameMs"] <= planned["answeredMs"]["left"]  # the model's side first
    assert planned["answeredMs"]["left"] <= 1500 + 5000  # within its budget, then as above
    page.assert_clean()


def test_a_replay_refused_while_every_slot_is_busy_is_tried_again_and_shown(stored, open_page):
    """Every replay slot (one per core) held by other clients: the page's requests get 429,
    say so, wait their Retry-After and are drawn once a slot frees, with no error left."""
    from mentalsim.repetitions import default_processes

    body = {"campaign": "stacked", "scene_index": 0, "order": "planner"}
    page = open_page(f"{stored.url}/?campaign=stacked")
    page.page.wait_for_selector("#replay-scene option[value='0']", state="attached")
    end = time.monotonic() + 4.0

    def hold() -> None:  # back-to-back planner replays: a slot is free only between them
        while time.monotonic() < end:
            _replay(stored.url, body)

    with ThreadPoolExecutor(default_processes()) as holders:
        held = [holders.submit(hold) for _ in range(default_processes())]
        time.sleep(0.5)
        page.page.click("#replay-load")
        page.page.wait_for_function("window.mentalsimReplay.stats.busy > 0", timeout=10_000)
        assert "slot is busy" in page.page.inner_text("#replay-panel")
        for each in held:
            each.result()
    page.page.wait_for_function("window.mentalsimReplay.stats.readyMs !== null", timeout=30_000)
    assert "damage" in page.page.inner_text("#replay-left .replay-summary")
    assert "damage" in page.page.inner_text("#replay-right .replay-summary")
    assert "ready in" in page.page.inner_text("#replay-status")
    assert page.errors and all("429" in e for e in page.errors)  # the refused tries
    page.errors.clear()
    page.assert_clean()


def test_a_pasted_scene_replays_and_a_bad_one_says_why(stored, open_page):
    shelf = json.loads((ROOT / "examples" / "supermarket_scene.json").read_text())
    page = open_page(f"{stored.url}/?campaign=stacked")
    page.page.select_option("#replay-source", "posted")
    page.page.fill("#replay-json", json.dumps(shelf))
    page.page.select_option("#replay-left-order", "highest_first")
    page.page.select_option("#replay-right-order", "nearest_first")
    page.page.click("#replay-load")
    page.page.wait_for_function("window.mentalsimReplay.stats.readyMs !== null", timeout=20_000)
    drawn = "Object.keys(window.mentalsimReplay.views.right.objects).sort()"
    assert page.page.evaluate(drawn) == sorted(o["id"] for o in shelf["objects"])
    assert "damage" in page.page.inner_text("#replay-left .replay-summary")
    page.page.fill("#replay-json", "{not json")
    page.page.click("#replay-load")
    assert "not JSON" in page.page.inner_text("#replay-status")
    shelf["objects"][0]["type"] = "anvil"
    page.page.fill("#replay-json", json.dumps(shelf))
    page.page.click("#replay-load")
    page.page.wait_for_function("window.mentalsimReplay.stats.readyMs !== null", timeout=20_000)
    assert "unknown object type 'anvil'" in page.page.inner_text("#replay-left .replay-summary")
    assert page.errors and all("422" in e for e in page.errors)  # the two refused requests
    page.errors.clear()
    page.assert_clean()


def test_the_live_curve_gains_a_point_when_each_batch_is_evaluated(campaign, open_page):
    assert campaign.evaluations() == 0
    page = open_page(campaign.dashboard.url)
    page.polled()
    assert _points_drawn(page, 2) == 0
    assert "No batch evaluated yet" in page.page.inner_text("#curve-empty")
    campaign.start_work()
    for points in (1, 2):  # the page stays open: each point arrives by polling
        page.page.wait_for_function(
            f"document.getElementById('curve-chart').dataset.points === '{points}'",
            timeout=240_000,
        )
        assert campaign.evaluations() >= points
        assert _points_drawn(page, 2) == points
    assert not page.page.is_visible("#curve-empty")
    page.assert_clean()


def test_the_charts_draw_the_campaign_data(finished, open_page):
    with finished.sessions() as session:
        evaluations = session.scalars(select(Evaluation).order_by(Evaluation.batch)).all()
        models = session.scalars(select(Model)).all()
    page = open_page(finished.dashboard.url)
    page.polled(2)
    page.page.wait_for_selector("#heatmap-svg")
    # learning curve: one median per evaluation, a marker each, the least-squares line
    assert _points_drawn(page, 2) == len(evaluations) == SCENES // BATCH
    promoted = sum(e.promoted for e in evaluations)
    assert (_points_drawn(page, 3), _points_drawn(page, 4)) == (
        promoted,
        len(evaluations) - promoted,
    )
    assert _points_drawn(page, 5) == 2
    fit = httpx.get(f"{finished.dashboard.url}/api/campaigns/small/curve", timeout=10).json()["fit"]
    (x0, y0), (x1, y1) = [(e.training_scenes, e.median) for e in evaluations]
    assert fit["slope"] == pytest.approx((y1 - y0) / (x1 - x0), abs=1e-9)  # two points: exact
    # preference patterns: an n x n heat map, the histogram, both views numbered 1..n
    assert page.number("document.querySelectorAll('#heatmap-svg rect.cell').length") == OBJECTS**2
    bars = page.number("document.getElementById('histogram-chart').dataset.bars")
    assert 1 <= bars <= VARIANTS * REPETITIONS  # at most one distinct sequence per plan
    assert page.number("document.querySelectorAll('#histogram-table tr').length") == 1 + bars
    for view in ("top", "front"):
        assert page.number(f"document.querySelectorAll('svg.scene-{view} polygon').length") == 3
        numbers = page.page.eval_on_selector_all(
            f"svg.scene-{view} g.order text", "nodes => nodes.map(n => n.textContent)"
        )
        assert sorted(numbers) == ["1", "2", "3"]
    first = page.page.eval_on_selector_all(
        "#histogram-table tr td:nth-child(2)", "cells => cells.map(c => c.textContent)"
    )[0]
    legend = page.page.eval_on_selector_all(
        "#order-legend li", "items => items.map(i => i.textContent.split(' ')[0])"
    )
    assert " → ".join(legend) == first  # the numbers follow the most frequent sequence
    # Table 2: a row per planned scene (one page), the total and the paper's total below
    assert page.number("document.querySelectorAll('#table2-table tbody tr.scene').length") == SCENES
    assert page.number("document.querySelectorAll('#table2-table tfoot tr').length") == 2
    # factory and models: what the database holds
    done = finished.count(Job, Job.status == "done")
    assert page.page.inner_text("#jobs-done") == str(done) == str(SCENES * VARIANTS)
    workers = finished.count(Worker)
    assert page.number("document.querySelectorAll('#workers-table tr').length") == 1 + workers
    rows = page.page.eval_on_selector_all(
        "#models-table td.status", "cells => cells.map(c => c.textContent)"
    )
    assert sorted(rows) == sorted(m.status for m in models)
    _screenshots(page)
    page.assert_clean()


def test_choosing_another_scene_redraws_its_preference_pattern(finished, open_page):
    page = open_page(finished.dashboard.url)
    page.page.wait_for_selector("#heatmap-svg")
    first = page.page.get_attribute("#heatmap-svg", "data-scene")
    other = next(str(i) for i in range(SCENES) if str(i) != first)
    page.page.select_option("#scene", other)
    page.page.wait_for_selector(f"#heatmap-svg[data-scene='{other}']")
    with finished.sessions() as session:
        sequences = session.scalars(
            select(Sample.sequence)
            .join(Variant, Variant.id == Sample.variant_id)
            .join(Scene, Scene.id == Variant.scene_id)
            .where(Scene.index == int(other))
        ).all()
    complete = [s for s in sequences if s is not None and len(s) == OBJECTS]
    counts = page.page.eval_on_selector_all(
        "#histogram-table tr td:nth-child(3)", "cells => cells.map(c => Number(c.textContent))"
    )
    assert sum(counts) == len(complete) >= 1  # the histogram counts this scene's plans
    page.assert_clean()


def test_an_unknown_campaign_or_scene_gives_a_404_message(finished, open_page):
    url = finished.dashboard.url
    for path, detail in (
        ("/api/campaigns/nope/curve", "no campaign 'nope'"),
        ("/api/campaigns/nope/table2", "no campaign 'nope'"),
        ("/api/campaigns/small/scenes/99/patterns", "campaign 'small' has no scene 99"),
    ):
        response = httpx.get(url + path, timeout=10)
        assert (response.status_code, response.json()) == (404, {"detail": detail})
    page = open_page(f"{url}/?campaign=nope")
    page.page.wait_for_selector("#curve-empty.error")
    assert page.page.inner_text("#curve-empty") == "no campaign 'nope'"
    assert all("404" in e for e in page.errors)  # the browser logs the failed requests only
    page.errors.clear()
    page.assert_clean()


def test_an_empty_database_renders_with_no_campaign_and_no_model(tmp_path, browser, open_page):
    with fresh_database("sqlite", tmp_path) as url:
        env = factory_env(url, f"redis://127.0.0.1:{free_port()}/0", tmp_path / "var")
        dashboard = Dashboard(env, tmp_path / "dashboard.log")
        try:
            page = open_page(dashboard.url)
            page.polled()
            assert "No campaign yet" in page.page.inner_text("#curve-empty")
            assert "No model yet" in page.page.inner_text("#models")
            assert "No worker has reported yet" in page.page.inner_text("#factory")
            assert page.page.inner_text("#queue-depth") == "broker down"
            assert page.page.inner_text("#jobs-done") == "0"
            page.assert_clean()
        finally:
            dashboard.stop()


def _screenshots(page: Page) -> None:
    """The whole page and the preference panel; into ``docs/`` with MENTALSIM_SCREENSHOTS."""
    target = os.environ.get("MENTALSIM_SCREENSHOTS")
    whole = page.page.screenshot(full_page=True)
    panel = page.page.locator("#preferences-panel").screenshot()
    assert whole[:8] == panel[:8] == b"\x89PNG\r\n\x1a\n"
    if target:
        folder = ROOT / target
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "dashboard.png").write_bytes(whole)
        (folder / "dashboard-preferences.png").write_bytes(panel)


def _replay_screenshot(page: Page) -> None:
    """Both 3-D views as the given order loses box_top; into ``docs/images/replay.png`` with
    MENTALSIM_SCREENSHOTS."""
    page.page.set_viewport_size({"width": 1256, "height": 900})  # a 1200 px wide figure
    lost = "window.mentalsimReplay.views.left.frames.findIndex(f => f.lost.length)"
    page.page.evaluate(f"window.mentalsimReplay.show({lost})")
    _save_screenshot(page.page.locator(".replay-views").screenshot(), "replay.png")


def _save_screenshot(png: bytes, name: str) -> None:
    """A PNG of the page, into ``$MENTALSIM_SCREENSHOTS/images/NAME`` when that is set."""
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    target = os.environ.get("MENTALSIM_SCREENSHOTS")
    if target:
        folder = ROOT / target / "images"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(png)


# ---- the night's history (issue 17, item 3) ----------------------------------------------

NIGHT_SCENES = 25  # more than a page of Table 2 (20)
PIANO = {"scenario": "logistics", "objects": [{"id": "x", "type": "piano", "position": [3, 0, 1]}]}


def _synthetic_plans(scene_json: dict, params: dict, entropy: tuple[int, ...]):
    """A job's work without physics: two repetitions whose Table 2 figures depend on the scene
    index (first-ranked cost per node 1 + (7 i mod 25) / 10), so that sorting reorders them."""
    index = entropy[1]
    first = 1.0 + (7 * index % NIGHT_SCENES) / 10
    rows = []
    for repetition in range(2):
        rows.append({
            "repetition": repetition, "sequence": ["box_bottom"], "cost": first,
            "node_costs": [first, first], "second_cost": None,
            "second_node_costs": [first + 1.0 + index / 100],
            "pruned": {"known_subtree": index % 3, "cost_exceeded": 1}, "total_nodes": 10,
            "simulated_nodes": 8, "significant_nodes": index % 5, "relaxed": False,
            "lost": None, "seconds": 0.01,
        })  # fmt: skip
    return rows, None


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    """A dashboard on the night of campaign 'night': 25 scenes planned over the last 8 h (their
    jobs' finishing times spread out afterwards), scene 25 failed, and two workers' histories."""
    from datetime import timedelta

    from sqlalchemy import update

    from mentalsim.factory.jobs import (
        CampaignSpec,
        enqueue_scenes,
        execute_job,
        get_or_create_campaign,
        record_worker,
    )
    from mentalsim.factory.storage import WorkerState, database_now, migrate
    from mentalsim.scene import load_scene

    tmp = tmp_path_factory.mktemp("night")
    url = f"sqlite:///{tmp / 'night.db'}"
    migrate(url, shipped_champions=False)
    scene = load_scene(STACKED)
    types = [o.type.name for o in scene.objects]
    spec = CampaignSpec("night", "logistics", types, variants=1, repetitions=2)
    engine = make_engine(url)
    sessions = make_sessions(engine)
    with sessions.begin() as session:
        campaign = get_or_create_campaign(session, spec)
        ids = enqueue_scenes(session, campaign, [[scene]] * NIGHT_SCENES)
        bad = Scene(campaign_id=campaign.id, index=NIGHT_SCENES)  # fails validation
        session.add(bad)
        session.flush()
        variant = Variant(scene_id=bad.id, variant=0, scene_json=PIANO)
        session.add(variant)
        session.flush()
        job = Job(variant_id=variant.id, campaign_id=campaign.id)
        session.add(job)
        session.flush()
        failing = job.id
    run = dict(worker="celery@night:1", max_attempts=3, heartbeat=60.0, stale_after=600.0)
    for job_id in ids:
        assert execute_job(sessions, job_id, work=_synthetic_plans, **run) == "done"
    assert execute_job(sessions, failing, **run) == "failed"  # the real planning: a bad scene
    night_states = ["starting", "working", "paused_load", "working", "outside_window",
                    "working", "stopped"]  # fmt: skip
    for state in night_states:
        with sessions.begin() as session:
            record_worker(session, "celery@night", state, host_cpu=40.0, other_cpu=20.0)
            record_worker(session, "celery@night", state)  # a heartbeat: no change
    with sessions.begin() as session:
        record_worker(session, "celery@evening", "working")
        record_worker(session, "celery@evening", "stopped")
        now = database_now(session)
        # the night went by: spread the finishing times and the state changes over 8 hours
        for offset, job_id in enumerate([*ids, failing]):
            at = now - timedelta(minutes=8 * 60 - 18 * offset)
            session.execute(update(Job).where(Job.id == job_id).values(finished_at=at))
        hours = {"celery@night": [8.0, 7.9, 5.5, 4.9, 2.0, 1.0, 0.5], "celery@evening": [9, 3]}
        for name, ago in hours.items():
            rows = session.scalars(
                select(WorkerState).where(WorkerState.worker == name).order_by(WorkerState.id)
            ).all()
            assert [r.state for r in rows][-1] == "stopped" and len(rows) == len(ago)
            for row, h in zip(rows, ago, strict=True):
                row.at = now - timedelta(hours=h)
        session.execute(
            update(Worker)
            .where(Worker.name == "celery@evening")
            .values(heartbeat_at=now - timedelta(hours=3))  # stopped long ago: folded
        )
    env = factory_env(url, f"redis://127.0.0.1:{free_port()}/0", tmp / "var")
    dashboard = Dashboard(env, tmp / "dashboard.log")
    dashboard.sessions = sessions
    dashboard.failing = failing
    yield dashboard
    dashboard.stop()
    engine.dispose()


def test_the_worker_state_history_gets_a_row_only_on_a_change(tmp_path):
    from mentalsim.factory.jobs import record_worker
    from mentalsim.factory.storage import WorkerState

    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        beats = ["working", "working", "working", "paused_load", "paused_load", "working",
                 "stopped", "stopped", "working"]  # fmt: skip
        changed, heartbeats = [], []
        for state in beats:
            with sessions.begin() as session:
                changed.append(record_worker(session, "celery@a", state, other_cpu=50.0))
                heartbeats.append(session.get(Worker, "celery@a").heartbeat_at)
        with sessions.begin() as session:  # another worker has its own history
            assert record_worker(session, "celery@b", "working")
        with sessions() as session:
            rows = session.execute(
                select(WorkerState.worker, WorkerState.state, WorkerState.at).order_by(
                    WorkerState.id
                )
            ).all()
            worker = session.get(Worker, "celery@a")
        engine.dispose()
    assert changed == [True, False, False, True, False, True, True, False, True]
    mine = [(state, at) for name, state, at in rows if name == "celery@a"]
    assert [s for s, _ in mine] == ["working", "paused_load", "working", "stopped", "working"]
    firsts = [heartbeats[i] for i, c in enumerate(changed) if c]
    assert [at for _, at in mine] == firsts  # each change at the beat that made it
    assert heartbeats == sorted(heartbeats) and worker.heartbeat_at == heartbeats[-1]
    assert (worker.state, worker.other_cpu) == ("working", 50.0)  # every beat updates the row
    assert [name for name, _, _ in rows].count("celery@b") == 1


def _history(page: Page) -> dict:
    page.page.wait_for_selector("#failed-table")
    return page.page.evaluate("window.mentalsimDashboard.history")


def test_the_history_panel_shows_a_failed_jobs_reason_and_its_link_opens_the_scene(
    night, open_page
):
    page = open_page(night.url)
    history = _history(page)
    row = page.page.locator(f"#failed-table tr[data-job='{night.failing}']")
    assert "SceneError" in row.inner_text() and "unknown object type 'piano'" in row.inner_text()
    # the throughput chart: every job and plan of the night, in its 10-minute bucket
    throughput = "window.mentalsimDashboard.charts.throughput.data.datasets"
    drawn = page.page.evaluate(f"{throughput}.map(d => d.data.reduce((a, b) => a + b, 0))")
    assert drawn == [2 * NIGHT_SCENES, NIGHT_SCENES, 1]  # plans, done, failed
    assert sum(1 for n in history["throughput"]["done"] if n) == NIGHT_SCENES  # 18 min apart
    assert len(history["buckets"]) == 24 * 6
    # the workers' chart: celery@night paused for load from 5.5 h to 4.9 h ago (0.6 h; a
    # worker of another test paused now adds seconds at most before it counts as lost)
    paused = sum(history["workers"]["paused_load"][:-1]) * 600 / 3600  # the last: so far
    assert paused == pytest.approx(0.6, abs=0.01)
    _history_screenshot(page)
    with page.page.expect_navigation():
        row.locator("a.scene-link").click()
    assert f"scene={NIGHT_SCENES}" in page.page.url and "campaign=night" in page.page.url
    page.page.wait_for_function(
        f"document.getElementById('replay-scene').value === '{NIGHT_SCENES}'", timeout=20_000
    )
    assert page.page.input_value("#campaign") == "night"
    page.page.wait_for_selector("#preferences-empty.error")  # it cannot be drawn, and why
    assert "unknown object type 'piano'" in page.page.inner_text("#preferences-empty")
    assert page.errors and all("422" in e for e in page.errors)  # that scene's pattern
    page.errors.clear()
    page.assert_clean()


def test_a_pause_for_load_shows_in_the_worker_state_history(night, open_page):
    from mentalsim.factory.jobs import record_worker

    with night.sessions.begin() as session:  # what the worker's heartbeat does
        assert record_worker(session, "celery@busy", "working", host_cpu=20.0, other_cpu=5.0)
    with night.sessions.begin() as session:  # the host got busy with other work
        assert record_worker(session, "celery@busy", "paused_load", host_cpu=95.0, other_cpu=90.0)
    page = open_page(night.url)
    _history(page)
    change = page.page.locator("#changes-table tr", has_text="celery@busy").first
    assert "paused for load" in change.inner_text()
    assert change.locator("td.state-paused_load").count() == 1
    last = page.number(
        "window.mentalsimDashboard.charts.workerStates.data.datasets"
        ".find(d => d.key === 'paused_load').data.length - 1"
    )
    value = page.page.evaluate(
        "window.mentalsimDashboard.charts.workerStates.data.datasets"
        f".find(d => d.key === 'paused_load').data[{last}]"
    )
    assert value > 0  # the bucket of now has a worker paused for load
    page.assert_clean()


def test_table2_rows_are_paged_and_sorted_by_a_clicked_column(night, open_page):
    table = httpx.get(f"{night.url}/api/campaigns/night/table2", timeout=10).json()
    assert len(table["scenes"]) == NIGHT_SCENES  # the failed scene has no plan
    page = open_page(f"{night.url}/?campaign=night")
    page.page.wait_for_selector("#table2-table")
    rows = "#table2-table tbody tr.scene"

    def scenes() -> list[int]:
        return [int(s) for s in page.page.eval_on_selector_all(
            rows, "rows => rows.map(r => r.dataset.scene)")]  # fmt: skip

    assert scenes() == list(range(20))
    assert page.number("document.querySelectorAll('#table2-table thead th').length") == 11
    footer = page.page.eval_on_selector_all(
        "#table2-table tfoot tr td:first-child", "cells => cells.map(c => c.textContent)"
    )
    assert footer == [f"total ({NIGHT_SCENES} scenes)", "paper total"]
    page.page.click("#table2-next")
    assert scenes() == list(range(20, NIGHT_SCENES))
    assert "page 2 of 2" in page.page.inner_text("#table2-page")
    assert page.page.is_disabled("#table2-next")
    first = sorted(table["scenes"], key=lambda s: (s["first_cost_per_node"]["mean"], s["scene"]))
    header = "#table2-table th[data-sort='first']"
    page.page.click(header)  # ascending, back to page 1
    assert scenes() == [s["scene"] for s in first[:20]] and scenes()[0] == 0
    page.page.click(header)  # descending
    assert scenes()[0] == first[-1]["scene"] == 7  # 7 * 7 mod 25 = 24, the largest
    page.page.click("#table2-table th[data-sort='significant']")
    significant = page.page.eval_on_selector_all(
        f"{rows} td:last-child", "cells => cells.map(c => parseFloat(c.textContent))"
    )
    assert significant == sorted(significant) and significant[0] == 0.0
    page.assert_clean()


def test_workers_stopped_long_ago_are_folded_behind_a_toggle(night, open_page):
    page = open_page(night.url)
    page.polled()
    listed = "Array.from(document.querySelectorAll('#workers-table tr td:first-child'))" \
        ".map(c => c.textContent)"  # fmt: skip
    names = page.page.evaluate(listed)
    assert "celery@night" in names and "celery@evening" not in names  # stopped 3 h ago
    toggle = page.page.locator("#workers-fold")
    assert toggle.inner_text() == "show 1 stopped worker"
    toggle.click()
    assert "celery@evening" in page.page.evaluate(listed)
    assert page.page.locator("#workers-table tr.folded").count() == 1
    page.polled(page.number("window.mentalsimDashboard.polls") + 1)  # stays open when polled
    assert "celery@evening" in page.page.evaluate(listed)
    page.page.click("#workers-fold")
    assert "celery@evening" not in page.page.evaluate(listed)
    assert page.page.inner_text("#workers-fold") == "show 1 stopped worker"
    page.assert_clean()


def _history_screenshot(page: Page) -> None:
    """The history panel of the night; into ``docs/images/history.png`` with
    MENTALSIM_SCREENSHOTS."""
    _save_screenshot(page.page.locator("#history-panel").screenshot(), "history.png")


def test_the_history_counts_workers_per_state_in_time_weighted_buckets(tmp_path):
    from datetime import datetime

    from sqlalchemy import update

    from mentalsim.factory.jobs import record_worker
    from mentalsim.factory.overview import night_history
    from mentalsim.factory.storage import WorkerState

    at = lambda hh, mm: datetime(2026, 12, 23, hh, mm)  # noqa: E731
    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        for state in ("working", "paused_load", "working"):
            with sessions.begin() as session:
                record_worker(session, "celery@a", state)
        with sessions.begin() as session:  # when it happened: before the range, 11:25, 11:30
            rows = session.scalars(select(WorkerState).order_by(WorkerState.id)).all()
            for row, moment in zip(rows, (at(11, 0), at(11, 25), at(11, 30)), strict=True):
                row.at = moment
            session.execute(update(Worker).values(heartbeat_at=at(11, 50)))  # then silent
        with sessions() as session:
            history = night_history(session, stale_after=60, hours=1, now=at(12, 5))
        engine.dispose()
    assert history["buckets"][0] == "2026-12-23T11:10:00Z" and len(history["buckets"]) == 6
    workers = {k: [round(v, 9) for v in values] for k, values in history["workers"].items()}
    assert workers["working"] == [1.0, 0.5, 1.0, 1.0, 0.1, 0.0]
    assert workers["paused_load"] == [0.0, 0.5, 0.0, 0.0, 0.0, 0.0]
    assert workers["lost"] == [0.0, 0.0, 0.0, 0.0, 0.9, 1.0]  # from 11:51; 12:00-12:05 so far
    assert [c["state"] for c in history["changes"]] == ["working", "paused_load"]  # in range
    assert history["throughput"]["done"] == [0] * 6 and history["failed"] == []
