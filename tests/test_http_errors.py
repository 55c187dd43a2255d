"""Errors answer by their role, the same in every app (mentalsim.app.http)."""

from __future__ import annotations

import logging

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from mentalsim_api.admission import PlanningBusy
from mentalsim_dashboard.deps import ReplayBusy
from pydantic import BaseModel
from sqlalchemy.exc import IntegrityError, OperationalError

from mentalsim.app.http import install_error_handlers
from mentalsim.errors import SceneError, UnavailableError
from mentalsim.factory.campaigns import CampaignError, CampaignExistsError, UnknownCampaignError
from mentalsim.factory.registry import UnknownModelError
from mentalsim.sequencing import NoModelError

RAISED = {
    "unknown-campaign": UnknownCampaignError("no campaign 'x'"),
    "unknown-model": UnknownModelError("no model version 9"),
    "no-model": NoModelError("no model for object set 'a,b'"),
    "taken": CampaignExistsError("campaign 'x' exists"),
    "bad-campaign": CampaignError("--batch must be positive"),
    "bad-scene": SceneError("objects[0].position must have 3 numbers"),
    "planning-busy": PlanningBusy(4, 7),
    "replay-busy": ReplayBusy("2 replays are being simulated already", 1),
    "registry-down": UnavailableError("the model registry is unavailable"),
    "database-down": OperationalError("SELECT 1", {}, Exception("connection refused")),
    "race": IntegrityError("INSERT", {}, Exception("unique")),
}


class Body(BaseModel):
    count: int


@pytest.fixture(scope="module")
def client():
    app = FastAPI()
    install_error_handlers(app, logging.getLogger("test"))

    @app.get("/raise/{name}")
    def _raise(name: str):
        raise RAISED[name]

    @app.post("/body")
    def _body(body: Body):
        return body

    with TestClient(app, raise_server_exceptions=False) as test_client:
        yield test_client


@pytest.mark.parametrize(
    ("name", "status"),
    [
        ("unknown-campaign", 404), ("unknown-model", 404), ("no-model", 404), ("taken", 409),
        ("bad-campaign", 422), ("bad-scene", 422), ("planning-busy", 429), ("replay-busy", 429),
        ("registry-down", 503), ("database-down", 503), ("race", 409),
    ],
)  # fmt: skip
def test_each_error_answers_with_the_status_of_its_role(client, name, status):
    response = client.get(f"/raise/{name}")
    assert response.status_code == status
    assert response.json()["detail"]
    if status == 503:  # infrastructure: no internals in the answer, a time to come back
        assert "connection refused" not in response.text
        assert response.headers["Retry-After"] == "5"


def test_busy_errors_say_when_to_retry(client):
    assert client.get("/raise/planning-busy").headers["Retry-After"] == "7"
    assert client.get("/raise/replay-busy").headers["Retry-After"] == "1"


def test_a_body_that_is_not_json_is_a_400_and_a_wrong_field_a_422_naming_it(client):
    broken = client.post("/body", content=b"{", headers={"Content-Type": "application/json"})
    assert broken.status_code == 400 and broken.json()["detail"].startswith("malformed JSON")
    wrong = client.post("/body", json={"count": "many"})
    assert wrong.status_code == 422 and wrong.json()["detail"].startswith("count: ")
