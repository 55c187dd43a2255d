"""Shipped champions: a new registry starts with them, and a campaign replaces one only by the
gate."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from sqlalchemy import func, select

from mentalsim.app.benchmarks.training import OBJECT_SET, synthetic_campaign
from mentalsim.factory import shipped
from mentalsim.factory.campaigns import learning_curve
from mentalsim.factory.registry import current_champion
from mentalsim.factory.storage import Model, Sample, make_engine, make_sessions
from mentalsim.factory.training import (
    SHIPPED_MIN_TEST_SCENES,
    fit_ranker,
    load_campaign_data,
    retrain,
)
from mentalsim.scene import object_set_key

pytestmark = pytest.mark.integration  # the recorded commands


def _campaign(sessions, name="night", scenes=24, **policy):
    return synthetic_campaign(
        sessions, name, scenes=scenes, variants=2, repetitions=6, initial=scenes, batch=1,
        n_features=16, **policy,
    )  # fmt: skip


def _ship(sessions, campaign, directory, *, reversed_labels=False):
    """Ship a champion fitted on every scene of ``campaign`` (its test scenes too, so it ranks
    them well), or, ``reversed_labels``, on every scene's orders reversed (it ranks them badly)."""
    with sessions() as session:
        data = load_campaign_data(session, campaign, up_to_batch=0)
    scenes = [replace(s, split="train") for s in data.scenes]
    if reversed_labels:
        scenes = [replace(s, sequences=[q[:, ::-1] for q in s.sequences]) for s in scenes]
    model = fit_ranker(replace(data, scenes=scenes))
    directory.mkdir(exist_ok=True)
    model.save(directory / "model.json")
    key = object_set_key(OBJECT_SET)
    index = {"champions": [{"object_set": key, "file": "model.json", "training_scenes": 24,
                            "trained_on": "a test's scenes"}]}  # fmt: skip
    (directory / shipped.INDEX).write_text(json.dumps(index))
    with sessions.begin() as session:
        return shipped.install(session, directory)


def test_a_fresh_registry_serves_the_shipped_champions(sessions, tmp_path):
    campaign = _campaign(sessions)  # its data only trains the shipped model here
    (version,) = _ship(sessions, campaign, tmp_path / "champions")
    with sessions() as session:
        row = session.get(Model, version)
        assert row.status == "champion" and row.reason.startswith("shipped champion")
        assert current_champion(session, OBJECT_SET) is not None
    with sessions.begin() as session:
        assert shipped.install(session, tmp_path / "champions") == []  # once per object set


def test_a_campaigns_model_does_not_replace_a_better_shipped_champion(sessions, tmp_path):
    campaign = _campaign(sessions)
    (version,) = _ship(sessions, campaign, tmp_path / "champions")
    outcome = retrain(sessions, campaign, 0)
    assert not outcome.promoted and f"champion v{version}" in outcome.reason
    with sessions() as session:
        champion = session.scalar(select(Model).where(Model.status == "champion"))
        assert champion.version == version
        (evaluation,) = learning_curve(session, "night")["evaluations"]
    assert evaluation["champion_version"] == version and evaluation["champion_shipped"]


def test_a_campaigns_model_replaces_a_worse_shipped_champion_through_the_gate(sessions, tmp_path):
    campaign = _campaign(sessions, scenes=72)
    (version,) = _ship(sessions, campaign, tmp_path / "champions", reversed_labels=True)
    outcome = retrain(sessions, campaign, 0)
    with sessions() as session:
        assert (
            len(load_campaign_data(session, campaign, up_to_batch=0).split("test"))
            >= SHIPPED_MIN_TEST_SCENES
        )
    assert outcome.promoted and outcome.champion_median is not None  # compared, then promoted
    with sessions() as session:
        assert session.get(Model, version).status == "retired"
        assert session.get(Model, outcome.version).status == "champion"
        (evaluation,) = learning_curve(session, "night")["evaluations"]
    assert evaluation["champion_version"] == version and evaluation["champion_shipped"]


def test_a_small_campaign_does_not_replace_even_a_worse_shipped_champion_and_keeps_its_samples(
    sessions, tmp_path
):
    campaign = _campaign(sessions, rejected_samples="discard")  # 24 scenes: 8 test scenes
    (version,) = _ship(sessions, campaign, tmp_path / "champions", reversed_labels=True)
    outcome = retrain(sessions, campaign, 0)
    assert outcome.median > outcome.champion_median  # the gate alone would promote it
    assert not outcome.promoted
    assert f"shipped champion v{version} is replaced on >= {SHIPPED_MIN_TEST_SCENES}" in (
        outcome.reason
    )
    with sessions() as session:
        assert session.get(Model, version).status == "champion"
        assert session.scalar(select(func.count()).where(Sample.rejected)) == 0  # no verdict
        against = learning_curve(session, "night")["against_shipped"]  # what the dashboard says
    assert against == {"version": version, "compared": 1, "beaten": None, "test_scenes": 8,
                       "min_test_scenes": SHIPPED_MIN_TEST_SCENES}  # fmt: skip


def test_campaign_show_says_whether_the_shipped_champion_was_beaten(sessions, tmp_path, capsys):
    from mentalsim.app.cli.main import main

    campaign = _campaign(sessions)
    (version,) = _ship(sessions, campaign, tmp_path / "champions")
    retrain(sessions, campaign, 0)
    with sessions() as session:
        url = session.get_bind().url.render_as_string(hide_password=False)
    with pytest.MonkeyPatch.context() as env:
        env.setenv("DATABASE_URL", url)
        assert main(["campaign", "show", "night"]) == 0
    out = capsys.readouterr().out
    assert f"rejected (against shipped v{version})" in out
    assert f"the shipped champion v{version}: not beaten yet" in out


def test_migrate_installs_the_shipped_champions_only_into_a_database_it_creates(tmp_path):
    from mentalsim.factory.storage import migrate

    url = f"sqlite:///{tmp_path / 'new.db'}"
    migrate(url)
    migrate(url)  # an existing registry is left alone
    engine = make_engine(url)
    with make_sessions(engine)() as session:
        keys = sorted(session.scalars(select(Model.object_set)))
    engine.dispose()
    assert keys == sorted(entry["object_set"] for entry in shipped.entries())


@pytest.fixture(scope="module")
def re_derived(tmp_path_factory):
    """Each shipped champion's recorded command, run as a user runs it from the repository's
    root, all at once (one core each): object set -> the directory it wrote."""
    import shlex
    import subprocess
    import sys

    root = shipped.DIRECTORY.parents[3]
    runs = {}
    for entry in shipped.entries():
        words = shlex.split(entry["command"])
        assert words[:3] == ["mentalsim", "dataset", "fit"] and words[-1] == "--ship"
        out = tmp_path_factory.mktemp("re-derived")
        command = [sys.executable, "-m", "mentalsim.app.cli.main", *words[1:], str(out)]
        runs[entry["object_set"]] = (
            out,
            subprocess.Popen(
                command, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
            ),
        )
    done = {}
    for key, (out, process) in runs.items():
        _, error = process.communicate(timeout=600)
        assert process.returncode == 0, error[-2000:]
        done[key] = out
    return done


@pytest.mark.parametrize("entry", shipped.entries(), ids=lambda e: e["object_set"])
def test_each_shipped_champion_is_re_derived_byte_for_byte_by_its_recorded_command(
    entry, re_derived
):
    """The index's command is the truth about a shipped model: run from the repository's root
    with the shipped data sets, it writes the very file that is shipped."""
    written = re_derived[entry["object_set"]] / entry["file"]
    assert written.read_bytes() == (shipped.DIRECTORY / entry["file"]).read_bytes()
