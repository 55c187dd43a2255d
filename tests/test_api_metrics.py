"""``GET /metrics`` of the API served by uvicorn with two workers, as Compose runs it (issue 15):
every scrape adds up the requests of both workers, and carries the factory's figures from a
real database and a real Redis."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from factory_support import free_port, redis_server, wait_for
from mentalsim.factory.storage import migrate

pytestmark = pytest.mark.integration  # uvicorn workers

KEY = "metrics-test-key-0123456789"


def _samples(text: str) -> dict[tuple[str, tuple], float]:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def test_metrics_add_up_both_uvicorn_workers_and_export_the_factory(tmp_path):
    database = f"sqlite:///{tmp_path / 'factory.db'}"
    migrate(database)  # with the shipped champions
    port = free_port()
    with redis_server(tmp_path / "redis") as broker:
        env = dict(
            os.environ, DATABASE_URL=database, REDIS_URL=broker.url, MENTALSIM_VAR=str(tmp_path),
            MENTALSIM_API_KEY=KEY, MENTALSIM_API_PORT=str(port), MENTALSIM_API_WORKERS="2",
        )  # fmt: skip
        env.pop("PROMETHEUS_MULTIPROC_DIR", None)
        log = (tmp_path / "api.log").open("w")
        server = subprocess.Popen(
            [sys.executable, "-m", "mentalsim_api"], env=env, stdout=log, stderr=subprocess.STDOUT
        )
        api = f"http://127.0.0.1:{port}"
        try:
            with httpx.Client(base_url=api, timeout=30) as client:

                def alive() -> bool:
                    try:
                        return client.get("/metrics").status_code == 200
                    except httpx.TransportError:
                        return False

                wait_for(alive, 60, "the API to answer")
                campaign = {"name": "m", "scenario": "logistics", "initial": 3, "max_scenes": 3}
                created = client.post("/v1/campaigns", json=campaign, headers={"X-API-Key": KEY})
                assert created.status_code == 201, created.text
                jobs = len(client.get("/v1/jobs", params={"campaign": "m"}).json())
                for _ in range(30):  # new connections: the kernel spreads them over both
                    with httpx.Client(base_url=api, timeout=30) as fresh:
                        assert fresh.get("/healthz").status_code == 200
                for _ in range(6):  # each scrape, whichever worker answers it, sees all 30
                    with httpx.Client(base_url=api, timeout=30) as fresh:  # a new connection
                        text = fresh.get("/metrics").text
                    samples = _samples(text)
                    key = (
                        "mentalsim_api_requests_total",
                        (("route", "/healthz"), ("status", "200")),
                    )
                    assert samples[key] == 30
        finally:
            server.terminate()
            server.wait(timeout=30)
            log.close()
    counted = {
        re.search(r"_(\d+)\.db$", p.name)[1] for p in (tmp_path / "metrics").glob("counter_*.db")
    }
    assert len(counted) == 2  # both workers counted requests: the sums above are of both
    assert samples[("mentalsim_factory_up", ())] == 1
    assert jobs == 15  # 3 scenes x 5 variants
    assert samples[("mentalsim_jobs", (("state", "queued"),))] == jobs
    assert samples[("mentalsim_queue_depth", ())] == jobs  # sent to the real broker
    assert samples[("mentalsim_workers", (("state", "working"),))] == 0
    assert samples[("mentalsim_plans_per_hour", ())] == 0
    champions = [k for k in samples if k[0] == "mentalsim_champion_tau_w"]
    assert len(champions) == 2  # the two shipped champions, by their cross-validated tau_w
    assert all(dict(labels)["measure"] == "cv" and 0 < samples[(name, labels)] <= 1
               for name, labels in champions)  # fmt: skip
