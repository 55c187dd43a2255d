"""Trainer commands of ``mentalsim``: ``campaign create|show``, ``trainer``,
``model list|rollback|unpin``, ``dataset export|replay`` and ``bench trainer``."""

from __future__ import annotations

import os
import socket
import sys
import tempfile
from pathlib import Path

from mentalsim.app.cli.options import add_actions, add_campaign_options, campaign_spec
from mentalsim.app.cli.output import print_figures, print_result


def _sessions():
    from mentalsim.factory.settings import load_settings
    from mentalsim.factory.storage import make_engine, make_sessions, migrate

    settings = load_settings()
    migrate(settings.database_url)
    return settings, make_sessions(make_engine(settings.database_url))


def _read(query, *args, **kwargs):
    """``query(session, *args, **kwargs)`` in a session of the configured database."""
    _, sessions = _sessions()
    with sessions() as session:
        return query(session, *args, **kwargs)


def _cmd_campaign_create(args) -> int:

    from mentalsim.factory.campaigns import create_campaign
    from mentalsim.factory.queue import sender
    from mentalsim.scenarios import load_scenario

    spec = campaign_spec(args, scenario=load_scenario(args.scenario), object_set=[])
    settings, sessions = _sessions()
    campaign = create_campaign(sessions, spec, send=sender(settings), progress=sys.stderr.isatty())
    print(
        f"campaign {campaign.name}: {spec.initial} initial scenes of {campaign.object_set} queued "
        f"({spec.initial * spec.variants} jobs); the trainer plans up to {spec.max_scenes} "
        f"scenes in batches of {spec.batch}; rejected batches' samples: "
        f"{campaign.params['rejected_samples']}, pair weights: {campaign.params['pair_weights']}"
    )
    return 0


def _cmd_campaign_show(args) -> int:
    from mentalsim.factory.campaigns import learning_curve

    return print_result(_read(learning_curve, args.name), args.json, _print_curve)


def _print_curve(curve: dict) -> None:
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

    return print_result(_read(list_models, args.object_set), args.json, _print_models)


def _print_models(models: list) -> None:
    if not models:
        print("no models yet (a trained campaign gets its first after its initial scenes)")
    for m in models:
        median = _number(m["metrics"].get("tau_w_median"))
        pin = " (pinned)" if m["pinned"] else ""
        print(f"v{m['version']:<4} {m['status']:<9} {m['object_set']}  {m['training_scenes']} "
              f"training scenes, tau_w {median}  {m['reason']}{pin}")  # fmt: skip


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

    dataset = _read(export_campaign, args.campaign, features=not args.no_features)
    size = write_dataset(dataset, args.out)
    samples = sum(len(v["samples"]["repetition"]) for s in dataset["scenes"] for v in s["variants"])
    partial = (
        " (partial: the scenes still being planned are left out)" if dataset["partial"] else ""
    )
    print(f"wrote {args.out}: campaign {args.campaign}, {len(dataset['scenes'])} scenes, "
          f"{samples} samples, {size / 1e6:.2f} MB{partial}")  # fmt: skip
    return 0


def _cmd_dataset_replay(args) -> int:
    from functools import partial

    from mentalsim.app.datasets import read_dataset, replay

    dataset = read_dataset(args.file)
    train = partial(
        replay, dataset, rejected_samples=args.rejected_samples, pair_weights=args.pair_weights,
        encoding=args.encoding, batch=args.batch, splits=args.splits,
        progress=sys.stderr.isatty() and not args.json,
    )  # fmt: skip
    result = _train_and_ship(args, train, partial(_replay_entry, args, dataset))
    return print_result(result, args.json, partial(_print_replay, args))


def _train_and_ship(args, train, entry) -> dict:
    """Run ``train(model_out=...)``, the model written to ``--model-out``; with ``--ship``, ship
    it (:func:`mentalsim.factory.shipped.ship`) under the object set key and index entry that
    ``entry(result)`` returns, the file shipped in ``result["shipped"]``."""
    from mentalsim.factory import shipped

    with tempfile.TemporaryDirectory(prefix="mentalsim-ship-") as scratch:
        shipping = args.ship is not None
        model_out = args.model_out or (Path(scratch) / "model.json" if shipping else None)
        result = train(model_out=model_out)
        if shipping:
            key, index_entry = entry(result)
            directory = Path(args.ship) if args.ship else shipped.DIRECTORY
            result["shipped"] = str(shipped.ship(Path(model_out), key, index_entry, directory))
    return result


#: What the replay and the fit call the options of their policy.
_POLICY_TITLES = {
    "rejected_samples": "rejected samples",
    "pair_weights": "pair weights",
    "feature_encoding": "features",
    "batch": "batches of",
    "base": "pair classifiers",
}


def _policy_text(policy: dict) -> str:
    """A replay's or a fit's policy as it prints it, e.g. ``pair weights none, features ...``."""
    return ", ".join(f"{title} {policy[k]}" for k, title in _POLICY_TITLES.items() if k in policy)


def _print_outputs(args, result: dict, model: str) -> None:
    """Where :func:`_train_and_ship` wrote and shipped ``model`` (e.g. "the model")."""
    if args.model_out:
        print(f"wrote {model} to {args.model_out}")
    if "shipped" in result:
        print(f"shipped {model} as {result['shipped']}")


def _print_replay(args, result: dict) -> None:
    print(f"replay of {result['campaign']} ({result['scenario']}, {result['scenes']} scenes): "
          f"{_policy_text(result['policy'])}")  # fmt: skip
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
    _print_outputs(args, result, "the final champion")


def _replay_entry(args, dataset, result) -> tuple[str, dict]:
    """The object set key and the shipped index entry of the replay's final champion."""
    from mentalsim.errors import MentalsimError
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
    return object_set_key(info["object_set"]), entry


def _cmd_dataset_fit(args) -> int:
    from functools import partial

    from mentalsim.app.datasets import fit, read_dataset

    datasets = [read_dataset(path) for path in args.files]
    train = partial(
        fit, datasets, pair_weights=args.pair_weights, encoding=args.encoding, base=args.base,
        progress=sys.stderr.isatty() and not args.json,
    )  # fmt: skip
    result = _train_and_ship(args, train, partial(_fit_entry, args))
    return print_result(result, args.json, partial(_print_fit, args))


def _fit_entry(args, result) -> tuple[str, dict]:
    """The object set key and the shipped index entry of the fitted model."""
    from mentalsim.scene import object_set_key

    policy = result["policy"]
    command = (
        f"mentalsim dataset fit {' '.join(args.files)} --pair-weights {policy['pair_weights']} "
        f"--encoding {policy['feature_encoding']} --base {policy['base']} --ship"
    )
    return object_set_key(result["object_set"]), {
        "training_scenes": result["training_scenes"],
        "trained_on": (
            f"{' + '.join(result['campaigns'])}: every scene ({result['training_scenes']} "
            f"{result['scenario']} scenes, {result['samples']} samples)"
        ),
        "command": command,
        "policy": {"rejected_samples": "all planned samples", **policy},
        "metrics": {"C": result["C"], "cv_tau_w_median": result["cv_tau_w_median"]},
    }


def _print_fit(args, result: dict) -> None:
    from mentalsim.factory.training import FOLDS

    print(f"fit on {' + '.join(result['campaigns'])}: {result['training_scenes']} scenes, "
          f"{result['variants']} variants, {result['samples']} samples; "
          f"{_policy_text(result['policy'])}")  # fmt: skip
    chosen = "" if result["C"] is None else f"C = {result['C']:.4g} by "
    print(f"{chosen}{FOLDS}-fold cross-validation over base scenes: tau_w median "
          f"{result['cv_tau_w_median']:.3f}; {result['seconds']['fit']:.1f} s")  # fmt: skip
    _print_outputs(args, result, "the model")


def bench_trainer(args) -> int:
    """``mentalsim bench trainer``."""
    from mentalsim.app.benchmarks.training import run_benchmark

    report = run_benchmark(
        scenes=args.scenes, variants=args.variants, repetitions=args.repetitions, seed=args.seed
    )
    return print_result(report, args.json, print_figures)


def add_bench_options(bench, *, positive) -> None:
    """The options of ``mentalsim bench trainer`` (``positive``: the main parser's type)."""
    bench.add_argument("--scenes", type=positive, default=80, help="base scenes")
    bench.add_argument("--variants", type=positive, default=5, help="variants per scene")
    bench.add_argument("--repetitions", type=positive, default=100, help="plans per variant")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--json", action="store_true")


#: A training policy's options (``pair_weights``: ``--pair-weights``) and their values.
_POLICY = {
    "rejected_samples": "discard|keep",
    "pair_weights": "none|regret",
    "encoding": "paper|linear",
    "base": "logistic|boosted_trees",
}


def _add_policy(parser, **helps: str) -> None:
    """The policy options of :data:`_POLICY` that ``helps`` names, each with its help."""
    for name, text in helps.items():
        parser.add_argument("--" + name.replace("_", "-"), metavar=_POLICY[name], help=text)


def _add_outputs(parser, model: str, model_out: str) -> None:
    """``--model-out`` (its help: ``model_out``) and ``--ship`` of ``model``, which
    :func:`_train_and_ship` reads, and ``--json``."""
    parser.add_argument("--model-out", help=model_out)
    parser.add_argument(
        "--ship", nargs="?", const="", metavar="DIR",
        help=f"ship {model} as DIR/<object set>.json and its index entry (default DIR: the "
        "shipped champions, shared/mentalsim/data/champions)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true")


def _add_campaign(commands) -> None:
    """Register ``mentalsim campaign create|show``; :mod:`.options` checks the options."""
    actions = add_actions(commands, "campaign", "trained campaigns (Algorithm 4)")
    create = actions.add_parser("create", help="create a trained campaign, queue its first scenes")
    create.add_argument("name", help="campaign name")
    create.add_argument("--scenario", required=True, help="logistics, supermarket or a .json file")
    create.add_argument("--initial", type=int, default=10, help="initial scenes (batch 0)")
    create.add_argument("--batch", type=int, default=5, help="scenes per later batch")
    create.add_argument("--max-scenes", type=int, default=80, help="scenes in all")
    add_campaign_options(create)
    _add_policy(
        create,
        rejected_samples="samples of a batch whose model the gate rejects: discard them from "
        "later trainings (Algorithm 4 line 8) or keep them (default: "
        "mentalsim.factory.training.DEFAULT_REJECTED_SAMPLES)",
        pair_weights="weigh every pairwise example alike, or by the planner's regret of its "
        "inversion (default: mentalsim.factory.training.DEFAULT_PAIR_WEIGHTS)",
    )
    create.set_defaults(func=_cmd_campaign_create)
    show = actions.add_parser("show", help="a campaign's learning curve (tau_w per batch)")
    show.add_argument("name", help="campaign name")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=_cmd_campaign_show)


def _add_dataset(commands, *, positive) -> None:
    """Register ``mentalsim dataset export|replay|fit``."""
    datasets = add_actions(commands, "dataset", "planned data sets: export, replay, fit")
    export = datasets.add_parser("export", help="a campaign's plans as a compact file")
    export.add_argument("--campaign", required=True, help="campaign name (in DATABASE_URL)")
    export.add_argument("--out", required=True, help="output file (gzip JSON, e.g. X.json.gz)")
    export.add_argument(
        "--no-features", action="store_true", help="leave the features out (replay computes them)"
    )
    export.set_defaults(func=_cmd_dataset_export)
    again = datasets.add_parser("replay", help="train on a data set batch by batch, as the trainer")
    again.add_argument("file", help="a data set written by dataset export")
    _add_policy(
        again, rejected_samples="(default: recorded)", pair_weights="(default: recorded)",
        encoding="features (default: recorded)",
    )  # fmt: skip
    again.add_argument("--batch", type=positive, help="scenes per retrain (default: recorded)")
    again.add_argument(
        "--splits", type=int, default=5, help="Fig. 13 point: random 2:1 splits (0: none)"
    )
    _add_outputs(again, "the final champion", "write the final champion's model JSON here")
    again.set_defaults(func=_cmd_dataset_replay)
    fit = datasets.add_parser("fit", help="the deployment model: one fit on every scene")
    fit.add_argument("files", nargs="+", metavar="FILE", help="data sets of one object set")
    _add_policy(
        fit, pair_weights="(default: today's)", encoding="features (default: today's)",
        base="pair classifiers (default: boosted_trees)",
    )  # fmt: skip
    _add_outputs(fit, "the model", "write the model JSON here")
    fit.set_defaults(func=_cmd_dataset_fit)


def _add_model(commands, *, positive) -> None:
    """Register ``mentalsim model list|rollback|unpin|install-shipped``."""
    models = add_actions(commands, "model", "the model registry")
    listing = models.add_parser("list", help="model versions, newest first")
    listing.add_argument("--object-set", help="only this object set (e.g. barrel,dhl_box)")
    listing.add_argument("--json", action="store_true")
    listing.set_defaults(func=_cmd_model_list)
    for name, help_, command in (
        ("rollback", "make an earlier version the champion again", _cmd_model_rollback),
        ("unpin", "let the gate replace a rolled-back champion again", _cmd_model_unpin),
    ):
        action = models.add_parser(name, help=help_)
        action.add_argument("version", type=positive, help="model version (see model list)")
        action.set_defaults(func=command)
    ship = models.add_parser(
        "install-shipped", help="the shipped champions, for object sets without a model yet"
    )
    ship.set_defaults(func=_cmd_model_install_shipped)


def add_commands(commands, *, positive) -> None:
    """Register the trainer subcommands on the ``mentalsim`` parser (``positive``: the main
    parser's argument type). ``bench trainer``: :func:`add_bench_options`."""
    _add_campaign(commands)
    _add_dataset(commands, positive=positive)
    trainer = commands.add_parser("trainer", help="run the trainer of every trained campaign")
    trainer.set_defaults(func=_cmd_trainer)
    _add_model(commands, positive=positive)
