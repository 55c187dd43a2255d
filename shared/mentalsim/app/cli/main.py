"""The ``mentalsim`` console command: one subcommand per job.

Errors a user can cause (a bad scene file, a bad option) print one line naming the problem and
exit with status 2; they never print a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from mentalsim import __version__
from mentalsim.app.cli.output import print_figures, print_result
from mentalsim.errors import MentalsimError, read_json


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _scale(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _seconds(text: str) -> float:
    value = _scale(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0, got {text!r}")
    return value


def _weights(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 6 comma-separated numbers, got {text!r}"
        ) from None
    if len(values) != 6 or any(not v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected 6 non-negative numbers, got {text!r}")
    return values


def _cmd_plan(args) -> int:
    from mentalsim.clustering import plan_scene
    from mentalsim.cost import DEFAULT_WEIGHTS
    from mentalsim.noise import NOISELESS, Noise
    from mentalsim.repetitions import plan_repetitions
    from mentalsim.robust import DEFAULT_BUDGET, plan_robust
    from mentalsim.scene import load_scene

    scene = load_scene(args.scene)
    noise = Noise().scaled(args.noise)
    weights = args.weights or DEFAULT_WEIGHTS
    report: dict = {}
    if args.nominal or args.exhaustive:
        nominal = plan_scene(scene, noise=NOISELESS, weights=weights, exhaustive=args.exhaustive)
        report["nominal"] = nominal.to_dict()
        found = nominal.sequence is not None
    else:
        answer = plan_robust(
            scene,
            seed=args.seed,
            noise=noise,
            weights=weights,
            time_budget=args.budget or DEFAULT_BUDGET,
            processes=args.processes,
        )
        report["answer"] = answer.to_dict()
        report["nominal"] = report["answer"].pop("nominal")
        found = answer.sequence is not None
    if args.repetitions > 1:
        repetitions = plan_repetitions(
            scene,
            args.repetitions,
            seed=args.seed,
            noise=noise,
            weights=weights,
            processes=args.processes,
            progress=sys.stderr.isatty() and not args.json,
        )
        report["repetitions"] = repetitions.to_dict()
    print_result(report, args.json, _print_plan)
    return 0 if found else 1


def _print_plan(report: dict) -> None:
    answer, nominal = report.get("answer"), report["nominal"]
    if (answer or nominal)["sequence"] is None:
        print("no feasible removal sequence: every order drops an object out of the workspace,")
        print("pushes the object to grasp away even after a re-grasp, or has no plannable grasp")
        return
    if answer:
        low, high = answer["damage_range"] or (math.nan, math.nan)
        print("removal sequence: " + " -> ".join(answer["sequence"]))
        print(
            f"expected damage under noise: {answer['expected_damage']:.3f} "
            f"± {answer['damage_std']:.3f} over {answer['runs']} runs (range {low:.3f}-"
            f"{high:.3f}), lost objects per run {answer['lost_per_run']:.2f}, "
            f"{answer['seconds']:.2f} s"
        )
        print(
            f"candidates ({answer['repetitions']} noisy repetitions, "
            f"{answer['failed_repetitions']} did not settle):"
        )
        for c in answer["candidates"]:
            mean = "    -  " if c["expected_damage"] is None else f"{c['expected_damage']:7.3f}"
            mark = " dropped" if c["dropped"] else ""
            print(
                f"  {mean} over {c['runs']:2d} runs  " + " -> ".join(c["sequence"])
                + f"  ({', '.join(c['sources'][:3])}{', ...' if len(c['sources']) > 3 else ''})"
                + mark
            )  # fmt: skip
    if nominal is not None and nominal["sequence"] is not None:
        lost = f", lost {', '.join(nominal['lost'])}" if nominal["lost"] else ""
        print(
            f"nominal plan: {' -> '.join(nominal['sequence'])}  cost {nominal['cost']:.3f}"
            f"{lost}  per node: " + ", ".join(f"{c:.3f}" for c in nominal["node_costs"])
        )
        pruned = ", ".join(f"{k} {v}" for k, v in nominal["pruned"].items() if v)
        print(
            f"tree: {nominal['total_nodes']} nodes, {nominal['simulated_nodes']} simulated, "
            f"{100 * nominal['pruned_fraction']:.0f}% pruned ({pruned or 'none'}), "
            f"{nominal['seconds']:.2f} s"
        )
    repetitions = report.get("repetitions")
    if repetitions:
        print(f"first-ranked sequences over {repetitions['repetitions']} repetitions:")
        for entry in repetitions["frequencies"]:
            print(f"  {entry['count']:4d}  " + " -> ".join(entry["sequence"]))
        labels = repetitions["labels"]
        width = max(len(label) for label in labels)
        print("preference weights w_ij (row removed before column):")
        print(" " * (width + 2) + " ".join(f"{label[:7]:>7}" for label in labels))
        for label, row in zip(labels, repetitions["preference_weights"], strict=True):
            cells = " ".join("      -" if v is None else f"{v:7.2f}" for v in row)
            print(f"  {label:<{width}}{cells}")


def _cmd_simulate(args) -> int:
    from mentalsim.robust import DEFAULT_BUDGET
    from mentalsim.scene import load_scene
    from mentalsim.whatif import STRATEGIES, simulate

    scene = load_scene(args.scene)
    order = args.order if args.order in STRATEGIES else [i.strip() for i in args.order.split(",")]
    champions = _registry_champions() if order == "model" else None
    answer = simulate(
        scene, order, seed=args.seed, trajectories=args.trajectories, champions=champions,
        time_budget=args.budget or DEFAULT_BUDGET,
    ).to_dict(trajectories=args.trajectories)  # fmt: skip
    if args.json or args.trajectories:
        print(json.dumps(answer, indent=None if args.trajectories else 2))
        return 0
    print(f"order ({answer['strategy']}): " + " -> ".join(answer["order"]))
    for step in answer["steps"]:
        cost = "    -  " if step["cost"] is None else f"{step['cost']:7.3f}"
        lost = f"  lost {', '.join(step['lost'])}" if step["lost"] else ""
        print(f"  {cost}  {step['object']} {step['outcome']}{lost}")
    print(
        f"cost {answer['cost']:.3f}, damage {answer['damage']:.3f} (lost: "
        f"{', '.join(answer['lost']) or 'none'}; not removable: "
        f"{', '.join(answer['failures']) or 'none'}), seed {answer['seed']}, "
        f"{answer['seconds']:.2f} s"
    )
    return 0


def _registry_champions():
    """Object set key -> (version, model) of its champion in the configured database."""
    from mentalsim.factory.registry import RegistryChampions
    from mentalsim.factory.settings import load_settings
    from mentalsim.factory.storage import make_engine, migrate

    url = load_settings().database_url
    migrate(url)  # a new embedded database starts with the shipped champions
    return RegistryChampions(make_engine(url))


def _cmd_generate(args) -> int:
    from mentalsim.generation import generate_scenes, write_scenes
    from mentalsim.scenarios import load_scenario

    scenario = load_scenario(args.scenario)
    scenes = generate_scenes(
        scenario,
        args.scenes,
        seed=args.seed,
        variants=args.variants,
        types=args.types.split(",") if args.types else None,
        progress=sys.stderr.isatty(),
    )
    paths = write_scenes(scenes, Path(args.out))
    print(f"wrote {len(paths)} scenes ({args.scenes} x {args.variants} variants) to {args.out}")
    return 0


def _cmd_features(args) -> int:
    from mentalsim.features import DEFAULT_ENCODING, scene_features
    from mentalsim.scene import load_scene
    from mentalsim.visibility import VisibilityCalibration

    scene = load_scene(args.scene)
    visibility = VisibilityCalibration.load(args.visibility) if args.visibility else None
    features = scene_features(
        scene,
        encoding=args.encoding or DEFAULT_ENCODING,
        visibility=visibility,
        progress=sys.stderr.isatty(),
    )
    if args.json:
        print(json.dumps(features.to_dict()))
        return 0
    print("slots: " + ", ".join(f"{slot} = {i}" for slot, i in features.slots.items()))
    width = max(len(name) for name in features.names)
    for name, value in zip(features.names, features.values, strict=True):
        print(f"{name:<{width}}  {value: .6g}")
    return 0


def _cmd_calibrate_visibility(args) -> int:
    from mentalsim.visibility import calibrate_scenario

    calibration, path = calibrate_scenario(
        args.scenario,
        args.types.split(",") if args.types else None,
        placements=args.placements,
        seed=args.seed,
        out=args.out,
        progress=sys.stderr.isatty(),
    )
    for name, entry in calibration.types.items():
        print(
            f"{name}: {entry.placements} placements ({entry.draws} drawn), "
            f"r_vis {entry.r_vis_mean:.3f} +- {entry.r_vis_std:.3f}, "
            f"{entry.mixture.n_components} x {entry.mixture.covariance_type}, {entry.seconds:.1f} s"
        )
    print(f"wrote {path}")
    return 0


def _cmd_bench_features(args) -> int:
    from mentalsim.app.benchmarks.features import run_benchmark
    from mentalsim.features import DEFAULT_ENCODING

    report = run_benchmark(
        scenes_per_scenario=args.scenes, seed=args.seed, repeats=args.repeats,
        encoding=args.encoding or DEFAULT_ENCODING,
    )  # fmt: skip
    return print_result(report, args.json, print_figures)


def _cmd_bench_factory(args) -> int:
    from mentalsim.app.benchmarks.factory import run_benchmark, run_external

    if args.external:
        report = run_external(jobs=args.jobs, repetitions=args.repetitions, workers=args.workers)
    else:
        report = run_benchmark(jobs=args.jobs, repetitions=args.repetitions, progress=not args.json)
    return print_result(report, args.json, print_figures)


def _cmd_bench_ranking(args) -> int:
    from mentalsim.app.benchmarks import ranking as ranking_benchmark

    return ranking_benchmark.run(args)


def _cmd_bench_api(args) -> int:
    from mentalsim.app.benchmarks.api import run_benchmark, run_fleet

    if args.fleet:
        report = run_fleet(rate=args.rate, seconds=args.seconds, requests=args.requests)
    else:
        report = run_benchmark(requests=args.requests, workers=args.workers, mode=args.mode)
    return print_result(report, args.json, print_figures)


def _cmd_bench_simulate(args) -> int:
    from mentalsim.app.benchmarks.whatif import run_benchmark, summary

    result = run_benchmark(requests=args.requests, seed=args.seed)
    print(json.dumps(result) if args.json else summary(result))
    return 0


def _cmd_bench_planner(args) -> int:
    from mentalsim.app.benchmarks.planner import PARTS, run_benchmark

    parts = args.parts.split(",")
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        raise MentalsimError(f"unknown part {unknown[0]!r}: choose from {', '.join(PARTS)}")
    report = run_benchmark(
        parts=parts,
        scenes_per_scenario=args.scenes,
        seed=args.seed,
        progress=not args.json,
        oracle_scenes=args.oracle_scenes,
        noise_scenes=args.noise_scenes,
        test_draws=args.test_draws,
        table2_scenes=args.table2_scenes,
    )
    return print_result(report, args.json, print_figures)


def _cmd_bench_strategy(args) -> int:
    from mentalsim.app.benchmarks.strategy import SCENARIOS, SEED, champion_paths, run_benchmark
    from mentalsim.robust import DEFAULT_BUDGET

    models = champion_paths(args.model, (args.scenario,) if args.scenario else SCENARIOS)
    report = run_benchmark(
        models=models, scenes_per_scenario=args.scenes, draws=args.draws,
        seed=SEED if args.seed is None else args.seed, budget=args.budget or DEFAULT_BUDGET,
        progress=not args.json,
    )  # fmt: skip
    return print_result(report, args.json, print_figures)


def _cmd_reproduce(args) -> int:
    from mentalsim.app.report import write_report
    from mentalsim.app.reproduction import FULL, QUICK, SCENARIOS, Config, live_factory, run

    out = Path(args.out)
    if args.report_only:  # draw again from DIR/results.json (e.g. after writing discussion.md)
        results = read_json(out / "results.json", "results")
        print(f"wrote {write_report(results, out)}")
        return 0
    sizes = dict(QUICK if args.quick else FULL)
    for name in sizes:
        if getattr(args, name) is not None:
            sizes[name] = getattr(args, name)
    scenarios = (args.scenario,) if args.scenario else None
    batch, seed, datasets = args.batch, args.seed, None
    if args.dataset:  # the plans come from the files: their sizes, seed and batches
        from mentalsim.app.datasets import read_dataset
        from mentalsim.app.reproduction import dataset_config

        datasets = [read_dataset(path) for path in args.dataset]
        scenarios, planned = dataset_config(datasets)
        sizes |= {k: planned[k] for k in ("scenes", "variants", "repetitions")}
        batch, seed = planned["batch"], planned["seed"]
    config = Config(
        scenarios=tuple(scenarios) if scenarios else SCENARIOS,
        batch=batch,
        seed=seed,
        processes=args.processes or 0,
        quick=args.quick,
        **sizes,
    )
    config.check()
    database_url, send = None, None
    if os.environ.get("DATABASE_URL"):
        from mentalsim.factory.settings import load_settings

        settings = load_settings()
        if live_factory(settings.database_url):
            from mentalsim.factory.queue import sender

            database_url, send = settings.database_url, sender(settings)
    if datasets and database_url:
        raise MentalsimError("--dataset runs here, not in a running factory: unset DATABASE_URL")
    results = run(
        config, out, database_url=database_url, send=send, datasets=datasets,
        progress=sys.stderr.isatty(),
    )  # fmt: skip
    report = write_report(results, out)
    print(f"wrote {report}, {out / 'results.json'} and the figures")
    return 0


def _add_plan(commands) -> None:
    """Register ``mentalsim plan``."""
    p = commands.add_parser("plan", help="plan the damage-minimising removal order of a scene")
    p.add_argument("scene", help="scene JSON file")
    p.add_argument("--budget", type=_seconds, help="seconds for the robust answer (1.5)")
    p.add_argument("--nominal", action="store_true", help="the noiseless optimum only")
    p.add_argument(
        "--repetitions", "-r", type=_positive, default=1, help="also R noisy plans and w_ij"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the injected noise")
    p.add_argument("--noise", type=_scale, default=1.0, help="noise scale (0 = none)")
    p.add_argument("--weights", type=_weights, help="pose weights wx,wy,wz,wroll,wpitch,wyaw")
    p.add_argument("--exhaustive", action="store_true", help="nominal, without pruning")
    p.add_argument("--processes", type=_positive, help="parallel processes (default: cores)")
    p.add_argument("--json", action="store_true", help="print the full result as JSON")
    p.set_defaults(func=_cmd_plan)


def _add_simulate(commands) -> None:
    """Register ``mentalsim simulate``."""
    w = commands.add_parser(
        "simulate", help="carry out one removal order in physics: what if the robot took this?"
    )
    w.add_argument("scene", help="scene JSON file")
    w.add_argument(
        "--order", required=True,
        help="object ids in removal order (a,b,c), or planner, model, random, highest_first, "
        "nearest_first",
    )  # fmt: skip
    w.add_argument("--seed", type=int, default=0, help="seed of the noise draw (0)")
    w.add_argument("--budget", type=_seconds, help="seconds for --order planner (1.5)")
    w.add_argument(
        "--trajectories", action="store_true", help="print the replay's poses too (JSON)"
    )
    w.add_argument("--json", action="store_true", help="print the result as JSON")
    w.set_defaults(func=_cmd_simulate)


def _add_generate(commands) -> None:
    """Register ``mentalsim generate``."""
    g = commands.add_parser("generate", help="generate training scenes (Section 2.2)")
    g.add_argument("--scenario", required=True, help="logistics, supermarket or a .json file")
    g.add_argument("--scenes", type=_positive, required=True, help="base scenes")
    g.add_argument("--variants", type=_positive, default=5, help="noisy variants per scene")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--types", help="comma-separated object types (default: the scenario's set)")
    g.add_argument("--out", required=True, help="output directory")
    g.set_defaults(func=_cmd_generate)


def _add_features(commands) -> None:
    """Register ``mentalsim features``."""
    f = commands.add_parser("features", help="the scene features of Table 1 (23n + 17p values)")
    f.add_argument("scene", help="scene JSON file")
    f.add_argument("--encoding", help="feature encoding: paper (Table 1) or linear "
                   "(default: mentalsim.features.DEFAULT_ENCODING)")  # fmt: skip
    f.add_argument("--visibility", help="visibility calibration file (default: shipped/cached)")
    f.add_argument("--json", action="store_true", help='print {"names": [...], "values": [...]}')
    f.set_defaults(func=_cmd_features)


def _add_calibrate_visibility(commands) -> None:
    """Register ``mentalsim calibrate-visibility``."""
    c = commands.add_parser(
        "calibrate-visibility", help="fit the visibility mixtures of a scenario (Section 4.3.2)"
    )
    c.add_argument("--scenario", required=True, help="logistics, supermarket or a .json file")
    c.add_argument("--types", help="comma-separated object types (default: the scenario's set)")
    c.add_argument("--placements", type=_positive, help="random placements per type (2000)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", help="calibration file (default: the cache under var/visibility)")
    c.set_defaults(func=_cmd_calibrate_visibility)


def _add_reproduce(commands) -> None:
    """Register ``mentalsim reproduce``."""
    r = commands.add_parser(
        "reproduce", help="the paper's experiments: Table 2, Figs. 11-14, damage vs baselines"
    )
    r.add_argument("--scenario", help="a built-in scenario (default: all of them)")
    r.add_argument("--scenes", type=_positive, help="base scenes per scenario (80; quick 20)")
    r.add_argument("--variants", type=_positive, help="variants per scene (5; quick 3)")
    r.add_argument("--repetitions", type=_positive, help="plans per variant (100; quick 20)")
    r.add_argument("--splits", type=_positive, help="Fig. 13: random 2:1 splits (100; quick 20)")
    r.add_argument("--executions", type=_positive, help="damage runs per scene (5; quick 3)")
    r.add_argument("--batch", type=_positive, default=1, help="scenes per retrain (1)")
    r.add_argument("--quick", action="store_true", help="reduced sizes: about 15 min on 2 cores")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--processes", type=_positive, help="local processes (default: cores)")
    r.add_argument("--out", required=True, help="output directory (report.md, results.json)")
    r.add_argument(
        "--report-only", action="store_true", help="only redraw the report from DIR/results.json"
    )
    r.add_argument(
        "--dataset", action="append", metavar="FILE",
        help="the campaign's plans come from this data set (dataset export), trained under "
        "today's default policy; its sizes, seed and batch; a partial data set's missing "
        "batches are planned; repeatable",
    )  # fmt: skip
    r.set_defaults(func=_cmd_reproduce)


def _api_options(bench) -> None:
    bench.add_argument("--requests", type=_positive, default=400, help="requests per run")
    bench.add_argument("--workers", type=_positive, default=1, help="uvicorn worker processes")
    bench.add_argument(
        "--mode", choices=("model", "auto"), default="model",
        help="model: the prediction alone; auto: verified by a nominal simulation",
    )  # fmt: skip
    bench.add_argument(
        "--fleet", action="store_true",
        help="issue 16's fleet on 2 uvicorn workers: one client, Poisson arrivals (open loop), "
        "saturation, a burst of 64 plans with /healthz probed",
    )  # fmt: skip
    bench.add_argument("--rate", type=_scale, default=60.0, help="--fleet: open-loop requests/s")
    bench.add_argument("--seconds", type=_scale, default=60.0, help="--fleet: open-loop duration")
    bench.add_argument("--json", action="store_true")


def _factory_options(bench) -> None:
    bench.add_argument("--jobs", type=_positive, default=8, help="variants to plan")
    bench.add_argument("--repetitions", type=_positive, default=10, help="plans per variant")
    bench.add_argument(
        "--external", action="store_true",
        help="through the factory of DATABASE_URL and REDIS_URL and its running workers",
    )  # fmt: skip
    bench.add_argument(
        "--workers", type=_positive, default=1, help="--external: start once this many work"
    )
    bench.add_argument("--json", action="store_true")


def _planner_options(bench) -> None:
    bench.add_argument("--parts", default="speed,oracle,noise,table2", help="parts to run")
    bench.add_argument("--scenes", type=_positive, default=6, help="speed: scenes per scenario")
    bench.add_argument("--oracle-scenes", type=_positive, default=10, help="per scenario")
    bench.add_argument("--noise-scenes", type=_positive, default=20, help="per scenario")
    bench.add_argument("--test-draws", type=_positive, default=5, help="noise: runs per scene")
    bench.add_argument("--table2-scenes", type=_positive, default=80, help="per scenario")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--json", action="store_true")


def _strategy_options(bench) -> None:
    bench.add_argument(
        "--model", action="append", default=[], metavar="SCENARIO=FILE|DIR",
        help="a scenario's champion JSON, or a directory of <object set key>.json "
        "(default: the shipped champions); repeatable",
    )  # fmt: skip
    bench.add_argument("--scenario", help="a built-in scenario (default: all of them)")
    bench.add_argument("--scenes", type=_positive, default=40, help="scenes per scenario (40)")
    bench.add_argument("--draws", type=_positive, default=5, help="noise draws per scene")
    bench.add_argument("--seed", type=int, help="scene seed (default: the held-out one)")
    bench.add_argument("--budget", type=_seconds, help="seconds per robust plan (1.5)")
    bench.add_argument("--json", action="store_true")


def _simulate_options(bench) -> None:
    bench.add_argument("--requests", type=_positive, default=60, help="requests of each kind")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--json", action="store_true")


def _features_options(bench) -> None:
    bench.add_argument("--scenes", type=_positive, default=5, help="scenes per scenario")
    bench.add_argument("--repeats", type=_positive, default=5, help="timings per scene")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--encoding", help="feature encoding (default: the default)")
    bench.add_argument("--json", action="store_true")


def _ranking_options(bench) -> None:
    bench.add_argument(
        "--data", type=Path, metavar="DIR",
        help="your directory of label-ranking *.csv files, e.g. the KEBI benchmark data sets "
        "(docs/references.md; default: $MENTALSIM_LABEL_RANKING_DATA)",
    )  # fmt: skip
    bench.add_argument("--json", action="store_true", help="print the results as JSON")
    bench.add_argument(
        "--no-speed", action="store_true",
        help="skip the speed measurement on 40,000 synthetic samples (about 20 s)",
    )  # fmt: skip


def _add_bench(commands) -> None:
    """Register ``mentalsim bench`` and its benchmarks: name, help, options and command."""
    from functools import partial

    from mentalsim.app.cli import trainer as trainer_cli

    bench = commands.add_parser("bench", help="speed and quality benchmarks")
    benches = bench.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    for name, help_, options, command in (
        ("api", "POST /v1/sequence latency, 1 and 16 clients", _api_options, _cmd_bench_api),
        ("factory", "plans per hour through 1 and 2 workers", _factory_options,
         _cmd_bench_factory),
        ("planner", "planning speed, the oracle gap, damage under noise, Table 2",
         _planner_options, _cmd_bench_planner),
        ("strategy", "damage of the champion (model, verified auto), planner and baselines",
         _strategy_options, _cmd_bench_strategy),
        ("simulate", "POST /v1/simulate latency, 4 objects, 1 core", _simulate_options,
         _cmd_bench_simulate),
        ("features", "feature extraction time per scene", _features_options, _cmd_bench_features),
        ("trainer", "one retrain + evaluation at 80 x 5 x 100",
         partial(trainer_cli.add_bench_options, positive=_positive), trainer_cli.bench_trainer),
        ("ranking", "RPC on the label-ranking benchmark data sets (10-fold CV)",
         _ranking_options, _cmd_bench_ranking),
    ):  # fmt: skip
        parser = benches.add_parser(name, help=help_)
        options(parser)
        parser.set_defaults(func=command)


def _build_parser() -> argparse.ArgumentParser:
    """The ``mentalsim`` parser: its options and every command, in the order of its help."""
    parser = argparse.ArgumentParser(
        prog="mentalsim",
        description="Damage-avoiding manipulation planning by mental simulation.",
    )
    parser.add_argument("--version", action="version", version=f"mentalsim {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_plan(commands)
    _add_simulate(commands)
    _add_generate(commands)
    _add_features(commands)
    _add_calibrate_visibility(commands)
    _add_reproduce(commands)

    from mentalsim.app.cli import factory as factory_cli

    factory_cli.add_commands(commands, positive=_positive, scale=_scale)
    from mentalsim.app.cli import trainer as trainer_cli

    trainer_cli.add_commands(commands, positive=_positive)
    _add_bench(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except MentalsimError as error:
        print(f"mentalsim: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mentalsim: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `mentalsim ... | head`: the reader left, nothing to report
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
