"""What if the robot took them in this order? ``POST /v1/simulate`` and ``mentalsim simulate``
carry an order out in real physics (issue 17), on a real database with the shipped champions."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from mentalsim.damage import execute
from mentalsim.factory.storage import migrate
from mentalsim.scene import load_scene

pytestmark = pytest.mark.integration  # the API and the CLI

ROOT = Path(__file__).resolve().parents[1]
STACKED = ROOT / "examples" / "logistics_scene.json"  # box_top stands on box_bottom
KEY = "test-key-0123456789"


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("whatif")
    url = f"sqlite:///{tmp / 'factory.db'}"
    migrate(url)  # with the shipped champions: the README scene's object set has one
    with pytest.MonkeyPatch.context() as env:
        env.setenv("DATABASE_URL", url)
        env.setenv("MENTALSIM_VAR", str(tmp / "var"))
        env.setenv("MENTALSIM_API_KEY", KEY)
        env.setenv("MENTALSIM_API_ALLOWED_HOSTS", "testserver")
        env.setenv("REDIS_URL", "redis://127.0.0.1:1/0")
        from mentalsim_api.main import create_app

        with TestClient(create_app()) as test_client:
            yield test_client


def _simulate(client, order, **body):
    scene = json.loads(STACKED.read_text())
    response = client.post("/v1/simulate", json={"scene": scene, "order": order, **body})
    assert response.status_code == 200, response.text
    return response.json()


def test_the_planners_order_costs_no_more_than_random_orders_on_a_stacked_scene(client):
    planned = _simulate(client, "planner", seed=0)
    assert planned["strategy"] == "planner" and not planned["lost"]
    assert planned["order"].index("box_top") < planned["order"].index("box_bottom")
    for seed in range(3):
        random = _simulate(client, "random", seed=seed)
        assert planned["damage"] <= random["damage"] + 1e-9, (planned, random)
    bottom_first = _simulate(client, ["box_bottom", "box_top", "bottle", "barrel"], seed=0)
    assert bottom_first["lost"] == ["box_top"]  # pulled out from under it, it falls off
    assert bottom_first["damage"] > planned["damage"] + 10


def test_simulate_answers_the_numbers_of_damage_execute_with_the_same_seed(client):
    order = ["bottle", "box_bottom", "box_top", "barrel"]
    for seed in (0, 7):
        answer = _simulate(client, order, seed=seed)
        run = execute(load_scene(STACKED), order, rng=np.random.default_rng(seed))
        assert answer["node_costs"] == run.node_costs
        assert (answer["cost"], answer["damage"]) == (run.cost, run.damage)
        assert (answer["lost"], answer["failures"], answer["sequence"]) == (
            run.lost, run.failures, run.sequence,
        )  # fmt: skip
        assert [s["cost"] for s in answer["steps"] if s["cost"] is not None] == run.node_costs


def test_model_order_is_the_champions_prediction(client):
    scene = json.loads(STACKED.read_text())
    predicted = client.post("/v1/sequence?mode=model", json=scene).json()
    answer = _simulate(client, "model")
    assert answer["strategy"] == "model" and answer["order"] == predicted["sequence"]


def test_an_order_that_is_not_the_scenes_objects_gets_422_naming_them(client):
    scene = json.loads(STACKED.read_text())
    response = client.post(
        "/v1/simulate", json={"scene": scene, "order": ["box_top", "box_top", "crate"]}
    )
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert "unknown 'crate'" in detail and "missing 'box_bottom'" in detail
    assert "repeated 'box_top'" in detail
    response = client.post("/v1/simulate", json={"scene": scene, "order": "tallest_first"})
    assert response.status_code == 422 and "order" in response.text


def test_trajectories_replay_each_step_and_a_four_object_answer_stays_under_1_mb(client):
    answer = _simulate(client, ["box_bottom", "box_top", "bottle", "barrel"], trajectories=True)
    assert len(json.dumps(answer)) < 1_000_000
    start = answer["replay"]["start"]
    assert set(start) == {"box_bottom", "box_top", "bottle", "barrel"}
    first = answer["steps"][0]
    frames = first["frames"]
    assert set(frames) == {"box_bottom", "box_top", "bottle", "barrel", "gripper"}
    assert np.allclose(frames["box_top"][0][:3], start["box_top"][:3], atol=1e-3)
    assert frames["box_bottom"][-1] is None  # taken out: no longer in the scene
    fell = np.linalg.norm(np.subtract(frames["box_top"][-1][:3], start["box_top"][:3]))
    assert fell > 0.05  # the box on top fell when the one under it was pulled out
    without = _simulate(client, ["box_bottom", "box_top", "bottle", "barrel"])
    assert without["steps"][0]["frames"] is None and without["replay"] is None
    assert without["node_costs"] == answer["node_costs"]  # recording changes nothing


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "mentalsim.app.cli.main", "simulate", str(STACKED), *args],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_cli_simulates_an_order_and_names_a_bad_one_without_a_traceback():
    done = _cli("--order", "box_bottom,box_top,bottle,barrel", "--seed", "0", "--json")
    assert done.returncode == 0, done.stderr
    answer = json.loads(done.stdout)
    run = execute(load_scene(STACKED), answer["order"], rng=np.random.default_rng(0))
    assert answer["node_costs"] == run.node_costs and answer["lost"] == ["box_top"]
    text = _cli("--order", "nearest_first")
    assert text.returncode == 0 and "order (nearest_first)" in text.stdout
    bad = _cli("--order", "box_top,bottle")
    assert bad.returncode == 2 and "missing 'box_bottom', 'barrel'" in bad.stderr
    assert "Traceback" not in bad.stderr
