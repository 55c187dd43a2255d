"""``mentalsim bench strategy`` at tiny size, with a champion trained here on planned scenes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mentalsim.app.benchmarks.strategy import RUN_CAP, STRATEGIES
from mentalsim.app.cli.main import main
from mentalsim.features import scene_features
from mentalsim.generation import generate_scenes
from mentalsim.planner import plan
from mentalsim.ranking import RPCRanker
from mentalsim.scenarios import BUILTIN_SCENARIOS


def _trained_logistics_model(path):
    """RPC on the nominal plans of 4 generated logistics scenes (a training seed)."""
    scenes = [g[0] for g in generate_scenes(BUILTIN_SCENARIOS["logistics"], 4, seed=0, variants=1)]
    X, Y = [], []
    for scene in scenes:
        order = plan(scene).sequence
        features = scene_features(scene)
        X.append(features.values)
        Y.append([order.index(i) + 1 for i in scene.ids])
    RPCRanker().fit(np.array(X), np.array(Y), feature_names=features.names).save(path)


@pytest.mark.integration  # scenes in forked processes
def test_the_strategy_benchmark_reports_every_strategy_with_sane_figures(tmp_path, capsys):
    model = tmp_path / "logistics.json"
    _trained_logistics_model(model)
    argv = ["bench", "strategy", "--model", f"logistics={model}", "--scenario", "logistics",
            "--scenes", "2", "--draws", "1", "--budget", "0.5", "--json"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert "supermarket" not in report and report["draws"] == 1
    summary = report["logistics"]
    assert summary["scenes"] == 2 and summary["model_file"] == str(model)
    for strategy in STRATEGIES:
        figures = summary[strategy]
        assert 1.0 <= figures["cost"] <= RUN_CAP  # at least one node, each costing >= 1
        assert figures["lost"] >= 0 and figures["failures"] >= 0
    for ratio in ("model_over_planner", "model_over_nearest_first", "auto_over_planner"):
        assert 0 < summary[ratio] < RUN_CAP
    assert summary["auto_verified_kept"] + summary["auto_planned"] == 2
    for row in report["per_scene"]:
        assert row["model"]["runs"] == 1
        assert sorted(row["planner"]["orders"][0]) == sorted(row["model"]["orders"][0])
        if row["auto_verified"]:  # a kept prediction is the model's order
            assert row["auto"]["orders"] == row["model"]["orders"]


def test_a_missing_champion_is_one_line_naming_the_file_and_exit_2(tmp_path, capsys):
    assert main(["bench", "strategy", "--model", str(tmp_path), "--scenes", "1"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.count("\n") == 0
    assert "no champion model for logistics" in error
    assert str(tmp_path / "barrel,detergent_bottle,dhl_box,dhl_box.json") in error
    assert main(["bench", "strategy", "--model", "nowhere"]) == 2
    assert "--model nowhere: not a directory" in capsys.readouterr().err
