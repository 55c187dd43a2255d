"""Trainer commands of ``mentalsim``: ``campaign create|show``, ``trainer``,
``model list|rollback|unpin``, ``dataset export|replay`` and ``bench trainer``."""

from __future__ import annotations

import json
import os
import socket
import sys
import tempfile
from pathlib import Path

from mentalsim.app.cli.options import add_campaign_options, campaign_spec


def _sessions():
    from mentalsim.factory.settings import load_settings
    from mentalsim.factory.storage import make_engine, make_sessions, migrate

    settings = load_settings()
    migrate(settings.database_url)
    return settings, make_sessions(make_engine(settings.database_url))


def _cmd_campaign_create(args) -> int:
    from functools import partial

    from mentalsim.factory.campaigns import create_campaign
    from mentalsim.factory.queue import producer, send_jobs
    from mentalsim.scenarios import load_scenario

    spec = campaign_spec(args, scenario=load_scenario(args.scenario), object_set=[])
    settings, sessions = _sessions()
    campaign = create_campaign(
        sessions, spec, send=partial(send_jobs, producer(settings)), progress=sys.stderr.isatty()
    )
    print(
        f"campaign {campaign.name}: {spec.initial} initial scenes of {campaign.object_set} queued "
        f"({spec.initial * spec.variants} jobs); the trainer plans up to {spec.max_scenes} "
        f"scenes in batches of {spec.batch}; rejected batches' samples: "
        f"{campaign.params['rejected_samples']}, pair weights: {campaign.params['pair_weights']}"
    )
    return 0


def _cmd_campaign_show(args) -> int:
    from mentalsim.factory.campaigns import learning_curve

    _, sessions = _sessions()
    with sessions() as session:
        curve = learning_curve(session, args.name)
    if args.json:
        print(json.dumps(curve, indent=2))
        return 0
    print(f"campaign {curve['campaign']}: {curve['scenario']} scenes of {curve['object_set']}")
    if curve["state"]:
        evaluated = sum(b["evaluated"] for b in curve["state"]["batches"].values())
        print(f"batches: {len(curve['state']['batches'])} enqueued, {evaluated} evaluated "
              f"of {curve['state']['total_batches']}")  # fmt: skip
    if curve["policy"]:
        print(f"policy: rejected batches' samples {curve['policy']['rejected_samples']}, "
              f"pair weights {curve['policy']['pair_weights']}")  # fmt: skip
    print("batch  train  test  tau_w median [Q1, Q3]   champion  verdict")
    for e in curve["evaluations"]:
        median = _number(e["tau_w_median"])
        quartiles = f"[{_number(e['tau_w_q1'])}, {_number(e['tau_w_q3'])}]"
        verdict = _verdict(e)
        if e["champion_version"] is not None and e["retrained"]:
            shipped = " shipped" if e["champion_shipped"] else ""
            verdict += f" (against{shipped} v{e['champion_version']})"
        print(f"{e['batch']:5d}  {e['training_scenes']:5d}  {e['test_scenes']:4d}  {median:>12} "
              f"{quartiles:<16} {_number(e['champion_tau_w_median']):>8}  {verdict}")  # fmt: skip
    against = curve["against_shipped"]
    if against and against["beaten"]:
        print(f"the shipped champion v{against['version']}: beaten at batch "
              f"{against['beaten']['batch']} by v{against['beaten']['version']}")  # fmt: skip
    elif against:
        print(f"the shipped champion v{against['version']}: not beaten yet ({against['compared']} "
              f"model(s) compared on {against['test_scenes']} test scenes; it is replaced on >= "
              f"{against['min_test_scenes']} only)")  # fmt: skip
    return 0


def _verdict(evaluation) -> str:
    if not evaluation["promoted"]:
        return "rejected" if evaluation["model_version"] is not None else "no model"
    if evaluation["retrained"]:
        return f"promoted v{evaluation['model_version']}"
    return f"kept v{evaluation['model_version']} (training set unchanged)"


def _number(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def _cmd_trainer(args) -> int:
    from mentalsim.app.embedded import trainer_command

    command = trainer_command()
    os.execv(command[0], command)  # becomes the trainer service: signals go straight to it
    return 0  # pragma: no cover


def _cmd_model_list(args) -> int:
    from mentalsim.factory.registry import list_models

    _, sessions = _sessions()
    with sessions() as session:
        models = list_models(session, args.object_set)
    if args.json:
        print(json.dumps(models, indent=2))
        return 0
    if not models:
        print("no models yet (a trained campaign gets its first after its initial scenes)")
    for m in models:
        median = _number(m["metrics"].get("tau_w_median"))
        pin = " (pinned)" if m["pinned"] else ""
        print(f"v{m['version']:<4} {m['status']:<9} {m['object_set']}  {m['training_scenes']} "
              f"training scenes, tau_w {median}  {m['reason']}{pin}")  # fmt: skip
    return 0


def _actor() -> str:
    import getpass

    return f"cli {getpass.getuser()}@{socket.gethostname()}"


def _cmd_model_rollback(args) -> int:
    from mentalsim.factory.registry import rollback

    _, sessions = _sessions()
    with sessions.begin() as session:
        row = rollback(session, args.version, actor=_actor())
        print(f"model v{row.version} is the champion of {row.object_set} again ({row.reason}); "
              f"the gate keeps it until `mentalsim model unpin {row.version}`")  # fmt: skip
    return 0


def _cmd_model_unpin(args) -> int:
    from mentalsim.factory.registry import unpin

    _, sessions = _sessions()
    with sessions.begin() as session:
        row = unpin(session, args.version, actor=_actor())
        print(f"model v{row.version} is unpinned: the gate may replace it again")
    return 0


def _cmd_model_install_shipped(args) -> int:
    from mentalsim.factory import shipped

    _, sessions = _sessions()
    with sessions.begin() as session:
        versions = shipped.install(session)
    if not versions:
        print("nothing to install: every shipped champion's object set has models already")
    for version in versions:
        print(f"installed the shipped champion as v{version}")
    return 0


def _cmd_dataset_export(args) -> int:
    from mentalsim.app.datasets import export_campaign, write_dataset

    _, sessions = _sessions()
    with sessions() as session:
        dataset = export_campaign(session, args.campaign, features=not args.no_features)
    size = write_dataset(dataset, args.out)
    samples = sum(len(v["samples"]["repetition"]) for s in dataset["scenes"] for v in s["variants"])
    partial = (
        " (partial: the scenes still being planned are left out)" if dataset["partial"] else ""
    )
    print(f"wrote {args.out}: campaign {args.campaign}, {len(dataset['scenes'])} scenes, "
          f"{samples} samples, {size / 1e6:.2f} MB{partial}")  # fmt: skip
    return 0


def _cmd_dataset_replay(args) -> int:
    from mentalsim.app.datasets import read_dataset, replay

    dataset = read_dataset(args.file)
    with tempfile.TemporaryDirectory(prefix="mentalsim-ship-") as scratch:
        shipping = args.ship is not None
        model_out = args.model_out or (Path(scratch) / "model.json" if shipping else None)
        result = replay(
            dataset,
            rejected_samples=args.rejected_samples,
            pair_weights=args.pair_weights,
            encoding=args.encoding,
            batch=args.batch,
            splits=args.splits,
            model_out=model_out,
            progress=sys.stderr.isatty() and not args.json,
        )
        if shipping:
            shipped_to = _ship(args, dataset, result, model_out)
            result["shipped"] = str(shipped_to)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    policy = result["policy"]
    print(f"replay of {result['campaign']} ({result['scenario']}, {result['scenes']} scenes): "
          f"rejected samples {policy['rejected_samples']}, pair weights "
          f"{policy['pair_weights']}, features {policy['feature_encoding']}, batches of "
          f"{policy['batch']}")  # fmt: skip
    print("batch  planned  train  tau_w median  champion  verdict")
    for b in result["batches"]:
        print(f"{b['batch']:5d}  {b['scenes_planned']:7d}  {b['training_scenes']:5d}  "
              f"{_number(b['tau_w_median']):>12}  {_number(b['champion_tau_w_median']):>8}  "
              f"{_verdict(b)}")  # fmt: skip
    final, fig13 = result["final"], result["fig13"]
    slope = "-" if result["fig14_slope"] is None else f"{result['fig14_slope']:+.4f} per scene"
    share = "-" if result["promoted_share"] is None else f"{100 * result['promoted_share']:.0f} %"
    print(f"Fig. 14 slope: {slope}; fitted models promoted after the initial batch: {share}")
    print(f"final champion: v{final['model_version']}, {final['training_scenes']} training "
          f"scenes, tau_w median {_number(final['tau_w_median'])} (the gate's test scenes), "
          f"{_number(final.get('tau_w_median_all_test_scenes'))} (all test scenes)")  # fmt: skip
    if final.get("regret_variants"):
        lost = 100 * final["regret_bound_lost_share"]
        print(f"its orders on the {final['regret_variants']} test variants: at least "
              f"{final['regret_bound_mean']:.3f} more damage than the best on average, "
              f"{lost:.0f} % at least 20 more (as a lost object)")  # fmt: skip
    if fig13:
        print(f"Fig. 13 at {fig13['scenes']} scenes: tau_w median {_number(fig13['tau_w_median'])}"
              f" over {fig13['splits']} random 2:1 splits (soft voting)")  # fmt: skip
    if args.model_out:
        print(f"wrote the final champion to {args.model_out}")
    if shipping:
        print(f"shipped the final champion as {shipped_to}")
    return 0


def _ship(args, dataset, result, model_path) -> Path:
    """Ship the replay's final champion (``mentalsim.factory.shipped.ship``) with what made it."""
    from mentalsim.errors import MentalsimError
    from mentalsim.factory import shipped
    from mentalsim.scene import object_set_key

    final, policy, info = result["final"], result["policy"], dataset["campaign"]
    if final["model_version"] is None:
        raise MentalsimError(f"{args.file}: the replay trained no model, nothing to ship")
    params = info["params"]
    command = (
        f"mentalsim dataset replay {args.file} --rejected-samples {policy['rejected_samples']} "
        f"--pair-weights {policy['pair_weights']} --encoding {policy['feature_encoding']} "
        f"--batch {policy['batch']} --splits {args.splits} --ship"
    )
    directory = Path(args.ship) if args.ship else shipped.DIRECTORY
    fig13 = result["fig13"] or {}
    entry = {
        "training_scenes": final["training_scenes"],
        "trained_on": (
            f"{info['name']}: {result['scenes']} {info['scenario']} scenes x "
            f"{params['variants']} variants x {params['repetitions']} repetitions, "
            f"final champion v{final['model_version']} of the replay"
        ),
        "command": command,
        "policy": policy,
        "metrics": {
            "tau_w_median_all_test_scenes": final.get("tau_w_median_all_test_scenes"),
            "regret_bound_mean": final.get("regret_bound_mean"),
            "fig13_tau_w_median": fig13.get("tau_w_median"),
        },
    }
    return shipped.ship(Path(model_path), object_set_key(info["object_set"]), entry, directory)


def _cmd_dataset_fit(args) -> int:
    from mentalsim.app.datasets import fit, read_dataset
    from mentalsim.factory import shipped
    from mentalsim.factory.training import FOLDS
    from mentalsim.scene import object_set_key

    datasets = [read_dataset(path) for path in args.files]
    with tempfile.TemporaryDirectory(prefix="mentalsim-ship-") as scratch:
        shipping = args.ship is not None
        model_out = args.model_out or (Path(scratch) / "model.json" if shipping else None)
        result = fit(
            datasets, pair_weights=args.pair_weights, encoding=args.encoding, base=args.base,
            model_out=model_out, progress=sys.stderr.isatty() and not args.json,
        )  # fmt: skip
        if shipping:
            policy = result["policy"]
            command = (
                f"mentalsim dataset fit {' '.join(args.files)} --pair-weights "
                f"{policy['pair_weights']} --encoding {policy['feature_encoding']} --base "
                f"{policy['base']} --ship"
            )
            entry = {
                "training_scenes": result["training_scenes"],
                "trained_on": (
                    f"{' + '.join(result['campaigns'])}: every scene ({result['training_scenes']}"
                    f" {result['scenario']} scenes, {result['samples']} samples)"
                ),
                "command": command,
                "policy": {"rejected_samples": "all planned samples", **policy},
                "metrics": {"C": result["C"], "cv_tau_w_median": result["cv_tau_w_median"]},
            }
            directory = Path(args.ship) if args.ship else shipped.DIRECTORY
            key = object_set_key(result["object_set"])
            result["shipped"] = str(shipped.ship(Path(model_out), key, entry, directory))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    policy = result["policy"]
    print(f"fit on {' + '.join(result['campaigns'])}: {result['training_scenes']} scenes, "
          f"{result['variants']} variants, {result['samples']} samples; pair weights "
          f"{policy['pair_weights']}, features {policy['feature_encoding']}, pair classifiers "
          f"{policy['base']}")  # fmt: skip
    chosen = "" if result["C"] is None else f"C = {result['C']:.4g} by "
    print(f"{chosen}{FOLDS}-fold cross-validation over base scenes: tau_w median "
          f"{result['cv_tau_w_median']:.3f}; {result['seconds']['fit']:.1f} s")  # fmt: skip
    if args.model_out:
        print(f"wrote the model to {args.model_out}")
    if "shipped" in result:
        print(f"shipped it as {result['shipped']}")
    return 0


def _cmd_bench_trainer(args) -> int:
    from mentalsim.app.benchmarks.training import run_benchmark

    report = run_benchmark(
        scenes=args.scenes, variants=args.variants, repetitions=args.repetitions, seed=args.seed
    )
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for key, value in report.items():
            if not isinstance(value, list | dict):
                print(f"{key}: {value}")
    return 0


def add_bench(benches, *, positive) -> None:
    """Register ``mentalsim bench trainer`` on the ``bench`` subparsers."""
    bench = benches.add_parser("trainer", help="one retrain + evaluation at 80 x 5 x 100")
    bench.add_argument("--scenes", type=positive, default=80, help="base scenes")
    bench.add_argument("--variants", type=positive, default=5, help="variants per scene")
    bench.add_argument("--repetitions", type=positive, default=100, help="plans per variant")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(func=_cmd_bench_trainer)


def _add_campaign(commands) -> None:
    """Register ``mentalsim campaign create|show``; :mod:`.options` checks the options."""
    campaign = commands.add_parser("campaign", help="trained campaigns (Algorithm 4)")
    actions = campaign.add_subparsers(dest="action", required=True, metavar="ACTION")
    create = actions.add_parser("create", help="create a trained campaign, queue its first scenes")
    create.add_argument("name", help="campaign name")
    create.add_argument("--scenario", required=True, help="logistics, supermarket or a .json file")
    create.add_argument("--initial", type=int, default=10, help="initial scenes (batch 0)")
    create.add_argument("--batch", type=int, default=5, help="scenes per later batch")
    create.add_argument("--max-scenes", type=int, default=80, help="scenes in all")
    add_campaign_options(create)
    create.add_argument(
        "--rejected-samples", metavar="discard|keep",
        help="samples of a batch whose model the gate rejects: discard them from later trainings "
        "(Algorithm 4 line 8) or keep them (default: "
        "mentalsim.factory.training.DEFAULT_REJECTED_SAMPLES)",
    )  # fmt: skip
    create.add_argument(
        "--pair-weights", metavar="none|regret",
        help="weigh every pairwise example alike, or by the planner's regret of its inversion "
        "(default: mentalsim.factory.training.DEFAULT_PAIR_WEIGHTS)",
    )  # fmt: skip
    create.set_defaults(func=_cmd_campaign_create)
    show = actions.add_parser("show", help="a campaign's learning curve (tau_w per batch)")
    show.add_argument("name", help="campaign name")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=_cmd_campaign_show)


def _add_dataset(commands, *, positive) -> None:
    """Register ``mentalsim dataset export|replay|fit``."""
    dataset = commands.add_parser("dataset", help="planned data sets: export, replay, fit")
    datasets = dataset.add_subparsers(dest="action", required=True, metavar="ACTION")
    export = datasets.add_parser("export", help="a campaign's plans as a compact file")
    export.add_argument("--campaign", required=True, help="campaign name (in DATABASE_URL)")
    export.add_argument("--out", required=True, help="output file (gzip JSON, e.g. X.json.gz)")
    export.add_argument(
        "--no-features", action="store_true", help="leave the features out (replay computes them)"
    )
    export.set_defaults(func=_cmd_dataset_export)
    again = datasets.add_parser("replay", help="train on a data set batch by batch, as the trainer")
    again.add_argument("file", help="a data set written by dataset export")
    again.add_argument("--rejected-samples", metavar="discard|keep", help="(default: recorded)")
    again.add_argument("--pair-weights", metavar="none|regret", help="(default: recorded)")
    again.add_argument("--encoding", metavar="paper|linear", help="features (default: recorded)")
    again.add_argument("--batch", type=positive, help="scenes per retrain (default: recorded)")
    again.add_argument(
        "--splits", type=int, default=5, help="Fig. 13 point: random 2:1 splits (0: none)"
    )
    again.add_argument("--model-out", help="write the final champion's model JSON here")
    again.add_argument(
        "--ship", nargs="?", const="", metavar="DIR",
        help="ship the final champion as DIR/<object set>.json and its index entry (default DIR: "
        "the shipped champions, shared/mentalsim/data/champions)",
    )  # fmt: skip
    again.add_argument("--json", action="store_true")
    again.set_defaults(func=_cmd_dataset_replay)
    fit = datasets.add_parser("fit", help="the deployment model: one fit on every scene")
    fit.add_argument("files", nargs="+", metavar="FILE", help="data sets of one object set")
    fit.add_argument("--pair-weights", metavar="none|regret", help="(default: today's)")
    fit.add_argument("--encoding", metavar="paper|linear", help="features (default: today's)")
    fit.add_argument("--base", metavar="logistic|boosted_trees",
                     help="pair classifiers (default: boosted_trees)")  # fmt: skip
    fit.add_argument("--model-out", help="write the model JSON here")
    fit.add_argument(
        "--ship", nargs="?", const="", metavar="DIR",
        help="ship the model as DIR/<object set>.json and its index entry (default DIR: the "
        "shipped champions, shared/mentalsim/data/champions)",
    )  # fmt: skip
    fit.add_argument("--json", action="store_true")
    fit.set_defaults(func=_cmd_dataset_fit)


def _add_model(commands, *, positive) -> None:
    """Register ``mentalsim model list|rollback|unpin|install-shipped``."""
    model = commands.add_parser("model", help="the model registry")
    models = model.add_subparsers(dest="action", required=True, metavar="ACTION")
    listing = models.add_parser("list", help="model versions, newest first")
    listing.add_argument("--object-set", help="only this object set (e.g. barrel,dhl_box)")
    listing.add_argument("--json", action="store_true")
    listing.set_defaults(func=_cmd_model_list)
    back = models.add_parser("rollback", help="make an earlier version the champion again")
    back.add_argument("version", type=positive, help="model version (see model list)")
    back.set_defaults(func=_cmd_model_rollback)
    loose = models.add_parser("unpin", help="let the gate replace a rolled-back champion again")
    loose.add_argument("version", type=positive, help="model version (see model list)")
    loose.set_defaults(func=_cmd_model_unpin)
    ship = models.add_parser(
        "install-shipped", help="the shipped champions, for object sets without a model yet"
    )
    ship.set_defaults(func=_cmd_model_install_shipped)


def add_commands(commands, *, positive) -> None:
    """Register the trainer subcommands on the ``mentalsim`` parser (``positive``: the main
    parser's argument type). ``bench trainer`` is added by :func:`add_bench`."""
    _add_campaign(commands)
    _add_dataset(commands, positive=positive)
    trainer = commands.add_parser("trainer", help="run the trainer of every trained campaign")
    trainer.set_defaults(func=_cmd_trainer)
    _add_model(commands, positive=positive)
