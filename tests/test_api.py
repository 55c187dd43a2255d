"""The API against a real database with a real trained model, real physics and features."""

from __future__ import annotations

import contextlib
import copy
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import given
from sqlalchemy.engine import make_url

from factory_support import fresh_database
from mentalsim.app.benchmarks.api import train_champion
from mentalsim.factory import shipped
from mentalsim.factory.jobs import CampaignSpec, get_or_create_campaign
from mentalsim.factory.storage import Model, make_engine, make_sessions
from mentalsim.features import scene_features
from mentalsim.generation import generate_scenes
from mentalsim.planner import plan
from mentalsim.ranking import RPCRanker
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.scene import object_set_key, parse_scene

pytestmark = pytest.mark.integration  # Redis, PostgreSQL and the API

ROOT = Path(__file__).resolve().parents[1]
KEY = "test-key-0123456789"


def _scene(name="logistics_scene.json"):
    return json.loads((ROOT / "examples" / name).read_text())


@pytest.fixture(autouse=True)
def _testclient_host(monkeypatch):
    """Starlette's TestClient sends ``Host: testserver``: allowed by the setting, not by default."""
    monkeypatch.setenv("MENTALSIM_API_ALLOWED_HOSTS", "testserver")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A database whose champion was trained on really planned logistics scenes."""
    tmp = tmp_path_factory.mktemp("api")
    with fresh_database("sqlite", tmp) as url:
        assert train_champion(url, "api").promoted
        yield url, tmp


@pytest.fixture
def client(trained, monkeypatch):
    url, tmp = trained
    monkeypatch.setenv("DATABASE_URL", url)
    monkeypatch.setenv("MENTALSIM_VAR", str(tmp / "var"))
    monkeypatch.setenv("MENTALSIM_API_KEY", KEY)
    monkeypatch.setenv("REDIS_URL", "redis://127.0.0.1:1/0")  # no broker: readiness says so
    from mentalsim_api.main import create_app

    with TestClient(create_app()) as test_client:
        yield test_client


def _example_in_the_trained_object_set():
    (scene,) = generate_scenes(BUILTIN_SCENARIOS["logistics"], 1, seed=99, variants=1)[0]
    return scene.to_dict()


def test_auto_mode_predicts_with_the_champion_of_the_object_set(client):
    response = client.post("/v1/sequence", json=_example_in_the_trained_object_set())
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["method"] == "model" and body["model_version"] == 1 and body["fallback"] is None
    assert sorted(body["sequence"]) == sorted(
        o["id"] for o in _example_in_the_trained_object_set()["objects"]
    )
    matrix = body["clusters"][0]["confidences"]
    assert all(
        abs(matrix[i][j] + matrix[j][i] - 1) < 1e-9 for i in range(4) for j in range(4) if i != j
    )


def test_plan_mode_always_plans(client):
    # 15 s: the nominal search must finish in the niced planning pool although the other tests
    # of a parallel run load both cores
    example = _example_in_the_trained_object_set()
    body = client.post("/v1/sequence?mode=plan&budget=15", json=example).json()
    assert body["method"] == "plan" and body["model_version"] is None
    assert body["clusters"][0]["plan_complete"] is True


def test_the_planning_processes_run_at_a_lower_priority_than_the_server(client):
    """So that a burst of plans leaves the server the CPU to answer /healthz and the model path."""
    from mentalsim_api.deps import PLANNING_NICENESS

    pool = client.app.state.mentalsim.planning_pool()
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    theirs = {pool.submit(os.getpriority, os.PRIO_PROCESS, 0).result(60) for _ in range(4)}
    assert theirs == {min(19, mine + PLANNING_NICENESS)}


def test_model_mode_uses_the_model_and_refuses_an_object_set_without_one(client):
    body = client.post("/v1/sequence?mode=model", json=_example_in_the_trained_object_set()).json()
    assert body["method"] == "model"
    shelf = client.post("/v1/sequence?mode=model", json=_scene("supermarket_scene.json"))
    assert shelf.status_code == 404
    assert "no model for object set 'can,cornflakes_box,salt_box,tomato_sauce_box'" in shelf.text


def test_a_reshaped_dhl_box_never_changes_the_answers_for_genuine_scenes(
    client, tmp_path, monkeypatch
):
    """S3: a scene that names a re-shaped box ``dhl_box`` is a 422 naming the command that
    calibrates it, and nothing is calibrated or cached in the request. The genuine scene of that
    object set, asked after it (the poisoning order, on a fresh app) and again after a second
    re-shaped one, gets the champion's answer both times."""
    monkeypatch.setenv("MENTALSIM_CACHE", str(tmp_path))  # an empty calibration cache
    genuine = _example_in_the_trained_object_set()
    reshaped = copy.deepcopy(genuine)
    for o in reshaped["objects"]:
        if o["type"] == "dhl_box":
            o.update(shape="box", size=[0.3, 0.1, 0.25], mass=0.25)

    def answers(scene):
        responses = {
            m: client.post(f"/v1/sequence?mode={m}", json=scene) for m in ("auto", "model")
        }
        return {m: (r.status_code, {k: v for k, v in r.json().items() if k != "seconds"})
                for m, r in responses.items()}  # fmt: skip

    genuine_answers = []
    for _ in range(2):
        for status, body in answers(reshaped).values():
            assert status == 422
            assert "object type 'dhl_box'" in body["detail"]
            assert "calibrate it first with `mentalsim features SCENE.json" in body["detail"]
        genuine_answers.append(answers(genuine))
    assert not (tmp_path / "visibility").exists()  # nothing was calibrated into the cache
    first, second = genuine_answers
    assert first == second
    for status, body in first.values():
        assert status == 200 and body["method"] == "model" and body["model_version"] == 1


def test_auto_mode_without_a_model_falls_back_to_planning_and_says_so(client):
    body = client.post("/v1/sequence", json=_scene("supermarket_scene.json")).json()
    assert body["method"] == "plan"
    assert body["fallback"].startswith("no model for object set")
    assert body["sequence"].index("salt") < body["sequence"].index("cornflakes")


def test_eight_objects_are_split_into_clusters_each_decided_alone(client):
    scene = _scene()
    far = copy.deepcopy(scene["objects"])
    for o in far:
        o["id"] += "_far"
        o["position"][1] -= 0.75
    scene["objects"] += far
    body = client.post("/v1/sequence?mode=plan&budget=3", json=scene).json()
    assert len(body["clusters"]) == 2 and all(len(c["objects"]) == 4 for c in body["clusters"])
    assert body["sequence"] == [i for c in body["clusters"] for i in c["sequence"]]
    assert sorted(body["sequence"]) == sorted(o["id"] for o in scene["objects"])
    for suffix in ("", "_far"):  # the box on top comes off before the box it stands on
        assert body["sequence"].index(f"box_top{suffix}") < body["sequence"].index(
            f"box_bottom{suffix}"
        )


def test_a_planned_answer_reports_its_expected_damage_and_lost_objects(client):
    body = client.post("/v1/sequence?mode=plan", json=_scene()).json()
    (cluster,) = body["clusters"]
    assert cluster["runs"] >= 1 and cluster["expected_damage"] >= 3.0  # three nodes, each >= 1
    assert cluster["lost_per_run"] >= 0 and cluster["damage_std"] >= 0
    assert body["expected_damage"] == cluster["expected_damage"]
    assert body["lost_per_run"] == cluster["lost_per_run"]


def _model_of_the_example_predicting(order: list[str]) -> RPCRanker:
    """A real RPC model fitted on the logistics example's own features, always ranked ``order``:
    it predicts ``order`` for that scene."""
    scene = parse_scene(_scene())
    features = scene_features(scene)
    ranks = [order.index(i) + 1 for i in scene.ids]
    return RPCRanker().fit(
        np.repeat(features.values[None], 3, axis=0), np.array([ranks] * 3),
        feature_names=features.names,
    )  # fmt: skip


@pytest.fixture
def serving(tmp_path, monkeypatch):
    """``serving(model)``: a client of the API whose fresh database has ``model`` as the
    champion of the logistics example's object set."""
    with contextlib.ExitStack() as stack:

        def serve(model: RPCRanker) -> TestClient:
            url = stack.enter_context(fresh_database("sqlite", tmp_path))
            engine = make_engine(url)
            with make_sessions(engine).begin() as session:
                session.add(Model(
                    version=1, campaign_id=None, status="champion", reason="test",
                    object_set=object_set_key(o["type"] for o in _scene()["objects"]),
                    parent_version=None, training_scenes=1, metrics={}, model=model.to_dict(),
                ))  # fmt: skip
            engine.dispose()
            monkeypatch.setenv("DATABASE_URL", url)
            monkeypatch.setenv("MENTALSIM_VAR", str(tmp_path / "var"))
            monkeypatch.setenv("MENTALSIM_API_KEY", KEY)
            monkeypatch.setenv("REDIS_URL", "redis://127.0.0.1:1/0")
            from mentalsim_api.main import create_app

            return stack.enter_context(TestClient(create_app()))

        yield serve


def test_verified_auto_falls_back_to_planning_when_the_models_order_loses_an_object(serving):
    # a model that predicts the bottom box first: box_top, lying on it, falls out of the
    # container when the bottom box is pulled out (the demo answer)
    bad = _model_of_the_example_predicting(["box_bottom", "box_top", "bottle", "barrel"])
    client = serving(bad)
    predicted = client.post("/v1/sequence?mode=model", json=_scene()).json()
    assert predicted["method"] == "model" and predicted["verified"] is None
    assert predicted["sequence"] == ["box_bottom", "box_top", "bottle", "barrel"]
    assert predicted["clusters"][0]["simulated_cost"] is None

    # the default 1.5 s leaves the robust race no run on a loaded 2-core machine
    body = client.post("/v1/sequence?budget=6", json=_scene()).json()
    (cluster,) = body["clusters"]
    assert body["method"] == "plan" and cluster["method"] == "plan"
    assert body["sequence"].index("box_top") < body["sequence"].index("box_bottom")
    assert body["verified"] is False and cluster["verified"] is False
    assert cluster["model_sequence"] == predicted["sequence"]
    assert cluster["simulated_lost"] == ["box_top"] and cluster["simulated_cost"] > 3.0
    assert "loses box_top when simulated: planned" in body["fallback"]
    assert body["model_version"] is None and cluster["expected_damage"] >= 3.0


def test_verified_auto_keeps_a_good_models_order(serving):
    nominal = plan(parse_scene(_scene())).sequence
    assert nominal.index("box_top") < nominal.index("box_bottom")
    client = serving(_model_of_the_example_predicting(nominal))
    body = client.post("/v1/sequence", json=_scene()).json()
    (cluster,) = body["clusters"]
    assert body["method"] == "model" and body["sequence"] == nominal
    assert body["verified"] is True and body["fallback"] is None and body["model_version"] == 1
    assert cluster["simulated_cost"] == pytest.approx(3.0, abs=0.05)  # three quiet nodes
    assert cluster["simulated_lost"] == [] and cluster["expected_damage"] is None
    # a budget too small to simulate in answers the prediction unverified
    quick = client.post("/v1/sequence?budget=0.2", json=_scene()).json()
    assert quick["method"] == "model" and quick["verified"] is None


def _with(path, value, scene=None):
    scene = copy.deepcopy(scene or _scene())
    target = scene
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return scene


@pytest.mark.parametrize(
    ("body", "status", "message"),
    [
        (_with(["objects", 0, "type"], "piano"), 422, "unknown object type 'piano'"),
        (_with(["objects", 0, "position", 0], 1e9), 422, "is absurd"),
        (_with(["objects", 0, "position", 1], False), 422, "objects.0.position.1"),
        (_with(["objects", 0, "position", 1], "0.0"), 422, "objects.0.position.1"),
        (_with(["objects", 0, "orientation"], [0, 0, 0]), 422, "objects.0.orientation"),
        (_with(["objects", 1, "id"], "box_bottom"), 422, "duplicate object id 'box_bottom'"),
        (
            _with(["objects", 0, "position"], [1.0, 0.0, 0.3]),
            422,
            "outside the logistics workspace",
        ),
        (_with(["objects", 0, "colour"], "red"), 422, "objects.0.colour"),
        (_with(["scenario"], "moon"), 422, "scenario"),
        (_with(["objects"], [_scene()["objects"][0]] * 13), 422, "at most 12"),
    ],
)
def test_invalid_scenes_get_a_4xx_naming_the_field(client, body, status, message):
    response = client.post("/v1/sequence", json=body)
    assert response.status_code == status, response.text
    assert message in response.json()["detail"]


def test_non_finite_numbers_are_a_422_not_a_500(client):
    text = json.dumps(_scene()).replace("3.0", "NaN", 1)
    response = client.post(
        "/v1/sequence", content=text, headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert "finite" in response.json()["detail"]


def test_interpenetrating_objects_are_a_422(client):
    scene = _with(["objects", 1, "position"], [3.0, 0.0, 0.309])
    response = client.post("/v1/sequence", json=scene)
    assert response.status_code == 422 and "interpenetrates" in response.json()["detail"]


def test_malformed_json_is_a_400_and_an_oversized_body_a_413(client):
    broken = client.post(
        "/v1/sequence", content=b'{"scenario": ', headers={"content-type": "application/json"}
    )
    assert broken.status_code == 400 and "malformed JSON" in broken.json()["detail"]
    huge = client.post(
        "/v1/sequence", content=b" " * 300_000, headers={"content-type": "application/json"}
    )
    assert huge.status_code == 413
    assert huge.json() == {"detail": "request body larger than 262144 bytes"}


def test_a_host_outside_the_allow_list_gets_400(trained, monkeypatch):
    """S6: a page that DNS-rebinds its own name to 127.0.0.1 sends that name as Host and gets
    400. By default only 127.0.0.1 and localhost are answered; the setting replaces them."""
    url, tmp = trained
    monkeypatch.setenv("DATABASE_URL", url)
    monkeypatch.setenv("MENTALSIM_VAR", str(tmp / "var"))
    monkeypatch.setenv("MENTALSIM_API_KEY", KEY)
    from mentalsim_api.main import create_app

    monkeypatch.delenv("MENTALSIM_API_ALLOWED_HOSTS")
    default = TestClient(create_app())
    monkeypatch.setenv("MENTALSIM_API_ALLOWED_HOSTS", "api, robots.example")
    configured = TestClient(create_app())
    cases = [
        (default, "127.0.0.1:8000", 200), (default, "localhost", 200),
        (default, "evil.example", 400), (default, "testserver", 400),
        (configured, "api:8000", 200), (configured, "robots.example", 200),
        (configured, "127.0.0.1", 400),
    ]  # fmt: skip
    for client, host, status in cases:
        assert client.get("/healthz", headers={"Host": host}).status_code == status, host
    rebound = default.post("/v1/sequence", json=_scene(), headers={"Host": "evil.example"})
    assert rebound.status_code == 400 and rebound.text == "Invalid host header"


def test_an_oversized_chunked_body_is_a_413_not_a_400(client):
    """S7: a body sent in chunks, without Content-Length, is counted as it arrives and refused
    with 413 once it passes 256 KiB, in 64 KiB chunks of one request (not one whole body)."""
    import asyncio

    import httpx

    received = []

    async def chunks():
        for _ in range(400 * 1024 // 65536 + 1):
            received.append(65536)
            yield b" " * 65536

    async def post():
        transport = httpx.ASGITransport(app=client.app)
        async with httpx.AsyncClient(transport=transport, base_url="http://testserver") as http:
            request = http.build_request(
                "POST",
                "/v1/sequence",
                content=chunks(),
                headers={"content-type": "application/json"},
            )
            assert "content-length" not in request.headers
            assert request.headers["transfer-encoding"] == "chunked"
            return await http.send(request)

    response = asyncio.run(post())
    assert response.status_code == 413, response.text
    assert response.json() == {"detail": "request body larger than 262144 bytes"}
    assert sum(received) <= 256 * 1024 + 65536  # refused at the first chunk past the limit


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("post", "/v1/campaigns"),
        ("post", "/v1/campaigns/api/scenes"),
        ("post", "/v1/models/1/promote"),
    ],
)
def test_routes_that_change_state_need_the_api_key(client, method, path):
    assert getattr(client, method)(path, json={}).status_code == 401
    assert getattr(client, method)(path, json={}, headers={"X-API-Key": "wrong"}).status_code == 401


def test_models_are_listed_and_a_promotion_is_served_without_a_restart(client, trained):
    models = client.get("/v1/models").json()
    assert models[0]["version"] == 1 and models[0]["status"] == "champion"
    engine = make_engine(trained[0])
    with make_sessions(engine).begin() as session:  # the trainer promotes a new champion
        old = session.get(Model, 1)
        old.status = "retired"
        session.add(Model(
            version=2, object_set=old.object_set, campaign_id=old.campaign_id,
            status="champion", reason="test", parent_version=1, training_scenes=2,
            metrics=old.metrics, model=old.model,
        ))  # fmt: skip
    body = client.post("/v1/sequence", json=_example_in_the_trained_object_set()).json()
    assert body["model_version"] == 2
    promoted = client.post("/v1/models/1/promote", headers={"X-API-Key": KEY})
    assert promoted.status_code == 200 and promoted.json()["status"] == "champion"
    assert (
        client.post("/v1/sequence", json=_example_in_the_trained_object_set()).json()[
            "model_version"
        ]
        == 1
    )


def test_the_model_path_answers_while_a_worker_holds_the_sqlite_write_lock(client, trained):
    """The champion's version lookup only reads: it neither waits for a writer (a worker storing
    a result) nor takes the write lock itself (the lookup once began ``BEGIN IMMEDIATE``)."""
    client.post("/v1/sequence?mode=model", json=_example_in_the_trained_object_set())  # warm
    engine = make_engine(trained[0])
    with make_sessions(engine).begin() as session:  # BEGIN IMMEDIATE: the write lock is held
        session.get(Model, 1)
        start = time.perf_counter()
        response = client.post("/v1/sequence?mode=model", json=_example_in_the_trained_object_set())
        seconds = time.perf_counter() - start
    engine.dispose()
    assert response.status_code == 200 and response.json()["model_version"] is not None
    assert seconds < 5  # a write lock would have made it wait for the 30 s busy timeout
    engine.dispose()


def test_a_campaign_with_an_unknown_training_policy_is_a_422(client):
    for field, detail in (
        ("rejected_samples", "rejected_samples: Input should be 'discard' or 'keep'"),
        ("pair_weights", "pair_weights: Input should be 'none' or 'regret'"),
    ):
        body = {"name": "p", "scenario": "logistics", field: "maybe"}
        response = client.post("/v1/campaigns", json=body, headers={"X-API-Key": KEY})
        assert response.status_code == 422 and response.json()["detail"] == detail


def test_a_campaign_that_would_generate_too_much_in_one_request_is_a_422_at_once(client):
    """S8: initial x variants scenes are generated inside the request (about 0.1 s each):
    1000 x 100 used to be accepted and hold the request, and SQLite's write lock, for hours."""
    started = time.perf_counter()
    for body, detail in (
        ({"initial": 1000, "variants": 100, "max_scenes": 1000},
         "body: initial x variants is 100000 variant scenes, more than 200"),
        ({"initial": 10, "batch": 100, "variants": 5, "max_scenes": 1000},
         "body: batch x variants is 500 variant scenes, more than 200"),
        ({"initial": 10, "variants": 10, "max_scenes": 10000},
         "body: max_scenes x variants is 100000 variant scenes, more than 20000"),
    ):  # fmt: skip
        body = {"name": "big", "scenario": "logistics", **body}
        response = client.post("/v1/campaigns", json=body, headers={"X-API-Key": KEY})
        assert response.status_code == 422 and response.json()["detail"] == detail
    assert time.perf_counter() - started < 5
    assert client.get("/v1/campaigns/big").status_code == 404  # nothing was stored


def test_a_campaign_request_has_the_bounds_of_the_campaign_spec(client):
    """One set of rules (``CampaignSpec``): the API's schema carries its bounds, and a rule
    between fields gets the CLI's message."""
    from mentalsim_api.schemas import CampaignCreate
    from pydantic import TypeAdapter

    spec = TypeAdapter(CampaignSpec).json_schema()["properties"]
    request = CampaignCreate.model_json_schema()["properties"]
    for field in ("name", "batch", "max_scenes", "variants", "repetitions", "seed"):
        for bound in ("minimum", "maximum", "minLength", "maxLength", "pattern"):
            assert request[field].get(bound) == spec[field].get(bound), (field, bound)
    assert request["initial"]["minimum"] == spec["initial"]["anyOf"][0]["minimum"] == 3
    body = {"name": "short", "scenario": "logistics", "initial": 10, "max_scenes": 5}
    response = client.post("/v1/campaigns", json=body, headers={"X-API-Key": KEY})
    assert response.status_code == 422
    assert response.json()["detail"] == "max_scenes (5) must not be below initial (10)"


def test_creating_a_campaign_whose_name_is_taken_is_a_409(client):
    body = {"name": "api", "scenario": "logistics", "initial": 3, "max_scenes": 3}
    response = client.post("/v1/campaigns", json=body, headers={"X-API-Key": KEY})
    assert response.status_code == 409
    assert response.json()["detail"] == "campaign 'api' exists already"


@pytest.fixture
def planning_campaign(client, trained):
    """A planning campaign (``mentalsim enqueue``) of the example logistics scene's objects."""
    engine = make_engine(trained[0])
    objects = sorted(o["type"] for o in _scene()["objects"])
    spec = CampaignSpec(name="robot", scenario="logistics", object_set=objects, repetitions=1)
    with make_sessions(engine).begin() as session:
        get_or_create_campaign(session, spec)
    engine.dispose()
    return "/v1/campaigns/robot/scenes"


def test_a_retried_scene_post_with_its_idempotency_key_queues_nothing_twice(planning_campaign,
                                                                              client):  # fmt: skip
    headers = {"X-API-Key": KEY, "Idempotency-Key": "pick-17"}
    first = client.post(planning_campaign, json={"scenes": [_scene()]}, headers=headers)
    again = client.post(planning_campaign, json={"scenes": [_scene()]}, headers=headers)
    assert (first.status_code, again.status_code) == (202, 202)
    assert again.json()["jobs"] == first.json()["jobs"] and len(first.json()["jobs"]) == 1
    assert (first.json()["replayed"], again.json()["replayed"]) == (False, True)
    other_scene = _with(["objects", 2, "position", 1], 0.40)  # the barrel, 5 cm aside
    other = client.post(planning_campaign, json={"scenes": [other_scene]}, headers=headers)
    assert other.status_code == 409
    assert other.json()["detail"] == "Idempotency-Key 'pick-17' was used with other scenes"
    fresh = client.post(planning_campaign, json={"scenes": [_scene()]}, headers={"X-API-Key": KEY})
    assert fresh.status_code == 202 and fresh.json()["jobs"] != first.json()["jobs"]


def test_a_scene_of_another_scenario_than_the_campaigns_is_a_422(planning_campaign, client):
    shelf = _scene("supermarket_scene.json")
    response = client.post(planning_campaign, json={"scenes": [shelf]}, headers={"X-API-Key": KEY})
    assert response.status_code == 422
    assert response.json()["detail"].startswith("scenes[0]: a supermarket scene of ")
    assert "campaign 'robot' plans logistics scenes of" in response.json()["detail"]


def test_scenes_posted_to_a_trained_campaign_are_a_409(client):
    response = client.post("/v1/campaigns/api/scenes", json={"scenes": [_scene()]},
                           headers={"X-API-Key": KEY})  # fmt: skip
    assert response.status_code == 409
    assert "is trained batch by batch" in response.json()["detail"]


def test_campaign_progress_and_jobs_are_readable(client):
    campaign = client.get("/v1/campaigns/api").json()
    assert campaign["evaluations"][0]["training_scenes"] == 2
    jobs = client.get("/v1/jobs", params={"campaign": "api", "status": "done"}).json()
    assert len(jobs) == 6
    assert client.get("/v1/campaigns/nothing").status_code == 404


def test_health_readiness_and_metrics(client, tmp_path, monkeypatch):
    assert client.get("/healthz").json() == {"status": "alive"}
    ready = client.get("/readyz")
    assert ready.status_code == 503 and ready.json()["broker"].startswith("unreachable")
    assert "mentalsim_api_requests_total" in client.get("/metrics").text


def test_without_its_database_the_api_answers_503_and_still_gives_sequences(tmp_path, monkeypatch):
    """E1: readiness and database routes say 503 with Retry-After, never 500; a sequence is
    still answered: by the champion loaded last, or planned when none was loaded."""
    from factory_support import redis_server

    with fresh_database("postgresql", tmp_path) as url, redis_server(tmp_path / "r") as broker:
        monkeypatch.setenv("DATABASE_URL", url)
        monkeypatch.setenv("REDIS_URL", broker.url)
        monkeypatch.setenv("MENTALSIM_VAR", str(tmp_path / "var"))
        monkeypatch.setenv("MENTALSIM_API_KEY", KEY)
        engine = make_engine(url)
        with make_sessions(engine).begin() as session:
            shipped.install(session)  # as a new registry starts
        engine.dispose()
        from mentalsim_api.main import create_app

        app = create_app()
        with TestClient(app) as client:
            assert client.get("/readyz").status_code == 200
            before = client.post("/v1/sequence", json=_scene(), params={"mode": "model"})
            assert before.json()["method"] == "model"  # the shipped champion, now loaded
            app.state.mentalsim.sessions.kw["bind"].dispose()
            import psycopg

            from factory_support import postgres_admin

            name = make_url(url).database
            with psycopg.connect(postgres_admin(), autocommit=True) as admin:
                admin.execute(f'DROP DATABASE "{name}" WITH (FORCE)')
            gone = client.get("/readyz")
            assert gone.status_code == 503 and gone.json()["database"].startswith("unreachable")
            for method, path in (("get", "/v1/models"), ("get", "/v1/campaigns")):
                answer = client.request(method, path)
                assert answer.status_code == 503 and answer.headers["Retry-After"] == "5"
            cached = client.post("/v1/sequence", json=_scene(), params={"mode": "model"})
            assert cached.status_code == 200 and cached.json() == before.json() | {
                "seconds": cached.json()["seconds"]
            }
            shelf = client.post("/v1/sequence", json=_scene("supermarket_scene.json"))
            assert shelf.status_code == 200 and shelf.json()["method"] == "plan"
            assert shelf.json()["fallback"] == (
                "the model registry is unavailable: planned by mental simulation"
            )
            unknown = client.post(
                "/v1/sequence", json=_scene("supermarket_scene.json"), params={"mode": "model"}
            )
            assert unknown.status_code == 503
            with psycopg.connect(postgres_admin(), autocommit=True) as admin:
                admin.execute(f'CREATE DATABASE "{name}"')  # for the fixture's clean-up


def test_the_api_starts_while_its_database_is_down_and_migrates_it_when_it_is_back(
    tmp_path, monkeypatch
):
    """E1: create_app() migrated first, so the API could not start before its database; now
    it starts, answers 503, and /readyz migrates the database once it exists, shipped
    champions included."""
    import uuid

    import psycopg

    from factory_support import postgres_admin, postgres_url, redis_server

    name = f"mentalsim_test_{uuid.uuid4().hex[:10]}"  # not created yet: "the database is down"
    url = postgres_url(name).replace("postgresql://", "postgresql+psycopg://", 1)
    with redis_server(tmp_path / "r") as broker:
        monkeypatch.setenv("DATABASE_URL", url)
        monkeypatch.setenv("REDIS_URL", broker.url)
        monkeypatch.setenv("MENTALSIM_VAR", str(tmp_path / "var"))
        monkeypatch.setenv("MENTALSIM_API_KEY", KEY)
        from mentalsim_api.main import create_app

        app = create_app()
        try:
            with TestClient(app) as client:
                assert client.get("/readyz").status_code == 503
                assert client.get("/v1/models").status_code == 503
                with psycopg.connect(postgres_admin(), autocommit=True) as admin:
                    admin.execute(f'CREATE DATABASE "{name}"')
                ready = client.get("/readyz")
                assert ready.status_code == 200 and ready.json()["models"] == "2 champion(s)"
                assert len(client.get("/v1/models").json()) == 2  # the shipped champions
        finally:
            app.state.mentalsim.sessions.kw["bind"].dispose()
            with psycopg.connect(postgres_admin(), autocommit=True) as admin:
                admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_racing_promotions_and_scene_posts_on_postgresql_get_success_or_409_never_500(
    tmp_path, monkeypatch
):
    """E2 on PostgreSQL, where transactions really run side by side: eight promotions of two
    versions at once, and eight posts of one scene under one Idempotency-Key at once."""
    from concurrent.futures import ThreadPoolExecutor

    from sqlalchemy import func, select

    from factory_support import redis_server
    from mentalsim.factory.storage import Job, ScenePost

    with fresh_database("postgresql", tmp_path) as url, redis_server(tmp_path / "r") as broker:
        for name, value in (
            ("DATABASE_URL", url),
            ("REDIS_URL", broker.url),
            ("MENTALSIM_VAR", str(tmp_path / "var")),
            ("MENTALSIM_API_KEY", KEY),
        ):
            monkeypatch.setenv(name, value)  # fmt: skip
        engine = make_engine(url)
        with make_sessions(engine).begin() as session:
            shipped.install(session)
            key = object_set_key(o["type"] for o in _scene()["objects"])
            champion = session.scalar(select(Model).where(Model.object_set == key))
            top = session.scalar(select(func.max(Model.version)))
            for version in (top + 1, top + 2):
                session.add(Model(
                    version=version, object_set=key, status="retired", reason="test",
                    training_scenes=1, metrics={}, model=champion.model,
                ))  # fmt: skip
            objects = sorted(o["type"] for o in _scene()["objects"])
            get_or_create_campaign(session, CampaignSpec(
                name="robot", scenario="logistics", object_set=objects, repetitions=1
            ))  # fmt: skip
        versions = [top + 1, top + 2] * 4
        from mentalsim_api.main import create_app

        with TestClient(create_app()) as client, ThreadPoolExecutor(8) as pool:
            promotions = list(pool.map(lambda v: client.post(
                f"/v1/models/{v}/promote", headers={"X-API-Key": KEY}
            ), versions))  # fmt: skip
            headers = {"X-API-Key": KEY, "Idempotency-Key": "pick-1"}
            posts = list(pool.map(lambda _: client.post(
                "/v1/campaigns/robot/scenes", json={"scenes": [_scene()]}, headers=headers
            ), range(8)))  # fmt: skip
            nul = client.get("/v1/models", params={"object_set": "\x00"})  # schemathesis found
            assert nul.status_code == 422 and "NUL" in nul.json()["detail"]  # it: a 500 on PG
        assert {r.status_code for r in promotions} <= {200, 409} and any(
            r.status_code == 200 for r in promotions
        ), [(r.status_code, r.text) for r in promotions]
        assert {r.status_code for r in posts} <= {202, 409}, [r.text for r in posts]
        with make_sessions(engine)() as session:
            champions = session.scalars(
                select(Model.version).where(Model.object_set == key, Model.status == "champion")
            ).all()
            assert len(champions) == 1
            assert session.scalar(select(func.count()).select_from(ScenePost)) == 1
            assert session.scalar(select(func.count()).select_from(Job)) == 1
        engine.dispose()


def test_the_generated_key_is_stored_with_mode_0600_and_reused(tmp_path):
    from mentalsim_api.security import load_or_create_key

    from mentalsim.factory.settings import load_settings

    settings = load_settings({"MENTALSIM_VAR": str(tmp_path)})  # no MENTALSIM_API_KEY
    key = load_or_create_key(settings)
    assert oct(os.stat(tmp_path / "api-key").st_mode & 0o777) == "0o600"
    assert load_or_create_key(settings) == key


@pytest.mark.parametrize(
    ("key_file", "env_key", "message"),
    [
        ("", None, "api-key: the API key has 0 characters, at least 16"),
        ("  \n", None, "api-key: the API key has 0 characters, at least 16"),
        (None, "secret", "MENTALSIM_API_KEY: the API key has 6 characters, at least 16"),
    ],
)
def test_an_empty_or_short_api_key_refuses_to_start_in_one_line(
    tmp_path, key_file, env_key, message
):
    if key_file is not None:
        (tmp_path / "api-key").write_text(key_file)
    env = {k: v for k, v in os.environ.items() if k != "MENTALSIM_API_KEY"}
    env |= {"MENTALSIM_VAR": str(tmp_path), "DATABASE_URL": f"sqlite:///{tmp_path / 'db'}"}
    if env_key is not None:
        env["MENTALSIM_API_KEY"] = env_key
    started = subprocess.run(
        [sys.executable, "-m", "mentalsim_api"], env=env, capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert started.returncode == 2
    assert started.stderr.count("\n") == 1 and message in started.stderr


def test_an_empty_api_key_header_is_no_key(client):
    body = {"name": "empty-key", "scenario": "logistics", "initial": 3, "max_scenes": 3}
    response = client.post("/v1/campaigns", json=body, headers={"X-API-Key": ""})
    assert response.status_code == 401


def _operations(document):
    for path, methods in document["paths"].items():
        for method, operation in methods.items():
            yield method, path, operation


def _valid(value, schema, document) -> bool:
    """Whether ``value`` validates against ``schema`` of the OpenAPI ``document`` (with
    schemathesis's validator)."""
    import jsonschema_rs

    root = {**schema, "components": document["components"]}
    return jsonschema_rs.Draft202012Validator(root).is_valid(value)


def test_every_operation_declares_the_schema_of_its_2xx_answer_and_the_package_version(client):
    """Issue 16: no untyped success (a generated client gets types, not ``Dict[str, Any]``); a
    non-JSON answer (/metrics) declares its media type; the version is the package's."""
    from importlib.metadata import version

    document = client.get("/openapi.json").json()
    assert document["info"]["version"] == version("mentalsim")
    operations = list(_operations(document))
    assert len(operations) == 13
    for method, path, operation in operations:
        ok = [s for s in operation["responses"] if s.startswith("2")]
        assert len(ok) == 1, (method, path)
        content = operation["responses"][ok[0]]["content"]
        for media, body in content.items():
            assert body.get("schema"), (method, path, media)
            if "$ref" in body["schema"] or body["schema"].get("items", {}).get("$ref"):
                ref = body["schema"].get("$ref") or body["schema"]["items"]["$ref"]
                name = ref.rsplit("/", 1)[1]
                assert document["components"]["schemas"][name]["properties"], name


def test_only_the_keyed_operations_declare_the_api_key_and_only_they_answer_401_without_it(
    client,
):
    """The ``ApiKey`` scheme (the ``X-API-Key`` header) is on exactly the operations that answer
    401 without a key: each operation is called without one."""
    document = client.get("/openapi.json").json()
    assert document["components"]["securitySchemes"] == {"ApiKey": {
        "type": "apiKey", "in": "header", "name": "X-API-Key",
        "description": "MENTALSIM_API_KEY, or the key generated into var/api-key",
    }}  # fmt: skip
    declared, refused = set(), set()
    for method, path, operation in _operations(document):
        if operation.get("security"):
            assert operation["security"] == [{"ApiKey": []}]
            declared.add((method, path))
        assert all(p["name"].lower() != "x-api-key" for p in operation.get("parameters", []))
        url = path.replace("{name}", "api").replace("{version}", "1")
        if client.request(method, url, json={}).status_code == 401:
            refused.add((method, path))
    assert declared == refused == {
        ("post", "/v1/campaigns"), ("post", "/v1/campaigns/{name}/scenes"),
        ("post", "/v1/models/{version}/promote"), ("post", "/v1/models/{version}/unpin"),
    }  # fmt: skip


def test_the_request_examples_are_the_example_files_and_answered(client):
    """Swagger's "Try it out" sends the README's scenes: the examples are ``examples/*.json``
    as they are, they validate against the request schemas, and the API answers them."""
    document = client.get("/openapi.json").json()
    files = {p.stem: json.loads(p.read_text()) for p in (ROOT / "examples").glob("*.json")}
    assert set(files) == {"logistics_scene", "supermarket_scene"}
    wraps = {
        "/v1/sequence": lambda s: s,
        "/v1/campaigns/{name}/scenes": lambda s: {"scenes": [s]},
        "/v1/simulate": lambda s: {"scene": s, "order": "planner", "seed": 0},
    }
    for path, wrap in wraps.items():
        body = document["paths"][path]["post"]["requestBody"]["content"]["application/json"]
        examples = {name: example["value"] for name, example in body["examples"].items()}
        assert examples == {name: wrap(scene) for name, scene in files.items()}, path
        for value in examples.values():
            assert _valid(value, body["schema"], document), (path, value)
    for scene in files.values():
        response = client.post("/v1/sequence", params={"budget": 0.5}, json=scene)
        assert response.status_code == 200, response.text


def test_every_error_answer_is_the_declared_message_body(client):
    """The handlers' 400, 401, 404, 409, 413 and 422 bodies validate against the ``Message``
    schema that their operation declares for that status; so does every declared 4xx/5xx but
    /readyz's 503 (its readiness body)."""
    document = client.get("/openapi.json").json()
    for _, path, operation in _operations(document):
        for status, response in operation["responses"].items():
            if status[0] in "45" and path != "/readyz":
                schema = response["content"]["application/json"]["schema"]
                assert schema == {"$ref": "#/components/schemas/Message"}, (path, status)
    keyed = {"X-API-Key": KEY}
    campaign = {"name": "api", "scenario": "logistics", "initial": 3, "max_scenes": 3}
    json_body = {"content-type": "application/json"}
    answers = [
        ("post", "/v1/sequence", client.post("/v1/sequence", content=b"{", headers=json_body)),
        ("post", "/v1/campaigns", client.post("/v1/campaigns", json=campaign)),
        ("get", "/v1/campaigns/{name}", client.get("/v1/campaigns/nothing")),
        ("post", "/v1/campaigns", client.post("/v1/campaigns", json=campaign, headers=keyed)),
        ("post", "/v1/sequence", client.post(
            "/v1/sequence", content=b" " * 300_000, headers=json_body)),
        ("post", "/v1/models/{version}/promote",
         client.post("/v1/models/99/promote", headers=keyed)),
        ("post", "/v1/sequence", client.post("/v1/sequence", json={"scenario": "mars"})),
    ]  # fmt: skip
    assert [a.status_code for _, _, a in answers] == [400, 401, 404, 409, 413, 404, 422]
    for method, path, answer in answers:
        declared = document["paths"][path][method]["responses"][str(answer.status_code)]
        schema = declared["content"]["application/json"]["schema"]
        assert _valid(answer.json(), schema, document), (path, answer.json())
        assert answer.json()["detail"]


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_schemathesis_with_the_key_finds_no_server_error_and_no_response_outside_the_schema(
    kind, trained, monkeypatch, tmp_path
):
    """Every operation fuzzed with the API key, so the keyed handlers run (campaigns are
    created, scenes posted, models promoted), on both databases. Campaign scenes are real
    generated ones, reused across a request's indices so a fuzzed size costs no minutes."""
    import schemathesis
    from hypothesis import HealthCheck, settings
    from schemathesis.specs.openapi.checks import positive_data_acceptance

    from factory_support import redis_server
    from mentalsim.factory import campaigns

    real, made = campaigns._generate, {}

    def generate(scenario_name, params, indices, progress):
        if scenario_name not in made:
            one = {"seed": 0, "variants": 1, "types": None}
            made[scenario_name] = real(scenario_name, one, range(1), False)
        (group,), object_set = made[scenario_name]
        variants = int(params.get("variants") if isinstance(params, dict) else params.variants)
        return [group * variants for _ in indices], object_set

    monkeypatch.setattr(campaigns, "_generate", generate)
    url, tmp = trained
    if kind == "postgresql":
        database = contextlib.ExitStack()
        url = database.enter_context(fresh_database("postgresql", tmp_path))
        assert train_champion(url, "api").promoted
    else:
        database = contextlib.nullcontext()
    monkeypatch.setenv("DATABASE_URL", url)
    monkeypatch.setenv("MENTALSIM_VAR", str(tmp / "var"))
    monkeypatch.setenv("MENTALSIM_API_KEY", KEY)
    from mentalsim_api.main import create_app

    failures = []
    with database, redis_server(tmp_path / "redis") as broker:
        monkeypatch.setenv("REDIS_URL", broker.url)  # a real broker: /readyz answers 200
        schema = schemathesis.openapi.from_asgi("/openapi.json", create_app())
        for operation in schema.get_all_operations():
            strategy = operation.ok().as_strategy()

            @settings(max_examples=25, deadline=None, database=None, derandomize=True,
                      suppress_health_check=list(HealthCheck))  # fmt: skip
            @given(case=strategy)
            def check(case):
                # a schema-valid scene may still be refused (an unknown type, outside the
                # workspace): that is the domain's validation, the one check left out
                # 120 s, not schemathesis' 10: a fuzzed plan's budget (up to 600 s) ends when
                # its race is decided, which a parallel run's load can delay past 10 s
                case.call_and_validate(
                    headers={"X-API-Key": KEY}, excluded_checks=[positive_data_acceptance],
                    timeout=120,
                )  # fmt: skip

            try:
                check()
            except Exception as error:  # collect every operation's failure, then report all
                failures.append(f"{operation.ok().label}: {error}")
    if failures:  # without a traceback: formatting this test's once crashed pytest itself
        pytest.fail("\n\n".join(failures), pytrace=False)  # ("AST constructor recursion ...")


def test_a_fresh_install_answers_the_readme_curl_with_the_shipped_learned_order(
    tmp_path, monkeypatch
):
    from mentalsim.factory.storage import migrate

    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    migrate(url)  # as every service does on a new machine: the shipped champions come with it
    monkeypatch.setenv("DATABASE_URL", url)
    monkeypatch.setenv("MENTALSIM_VAR", str(tmp_path / "var"))
    monkeypatch.setenv("MENTALSIM_API_KEY", KEY)
    monkeypatch.setenv("REDIS_URL", "redis://127.0.0.1:1/0")
    from mentalsim_api.main import create_app

    with TestClient(create_app()) as client:
        body = client.post("/v1/sequence", json=_scene()).json()  # the README's curl
        predicted = client.post("/v1/sequence?mode=model", json=_scene()).json()
    assert body["method"] == "model" and body["verified"] is True, body
    assert predicted["method"] == "model" and predicted["sequence"] == body["sequence"]
    assert body["sequence"].index("box_top") < body["sequence"].index("box_bottom")
