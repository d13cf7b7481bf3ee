"""The `spot-pipeline` command line: parses, calls the runner, prints. Bad input → exit 2."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import traceback
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from spot_pipeline import runner
from spot_pipeline.cache import OUTPUT_DIR as ENTRY_OUTPUT
from spot_pipeline.camera import parse_size
from spot_pipeline.dag import load_pipeline
from spot_pipeline.errors import InputError, StageError
from spot_pipeline.executors import make_executor
from spot_pipeline.manifest import OUTPUT_DIR
from spot_pipeline.params import parse_set_options
from spot_pipeline.viz import merge_recordings, open_recording

# Developers can run other stage modules (comma-separated import names) instead of the pipeline.
STAGES_ENV = "SPOT_PIPELINE_STAGES"

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="RGB-D demonstrations → object-centric SE(3) trajectory datasets.",
)
console = Console()
_debug = False


def _stage_modules() -> list[str] | None:
    value = os.environ.get(STAGES_ENV, "").strip()
    return [m.strip() for m in value.split(",") if m.strip()] if value else None


def _task_list(text: str) -> tuple[str, ...]:
    """Comma-separated tasks, where a YCB pair keeps its own comma (ycb:SOURCE,TARGET)."""
    tasks: list[str] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if tasks and tasks[-1].startswith("ycb:") and "," not in tasks[-1]:
            tasks[-1] += "," + part
        else:
            tasks.append(part)
    return tuple(tasks)


def _plan(
    folder: Path, cache: Path | None, set_: list[str] | None = None, until: str | None = None
) -> runner.Plan:
    overrides = parse_set_options(set_ or [])
    return runner.make_plan(folder, cache, overrides, until, _stage_modules())


FolderArg = typer.Argument(..., help="Capture folder with a spot.yaml manifest.")
CacheOpt = typer.Option(None, "--cache", help="Cache folder (default: $SPOT_CACHE or FOLDER/.spot-cache).")


@app.command()
def run(
    folder: Path = FolderArg,
    cache: Path | None = CacheOpt,
    set_: list[str] = typer.Option(None, "--set", help="Override a parameter: STAGE.PARAM=VALUE."),
    force: list[str] = typer.Option(None, "--force", help="Recompute STAGE and everything after it."),
    until: str | None = typer.Option(None, "--until", help="Stop after STAGE (and what it needs)."),
    executor: str = typer.Option("serial", "--executor", help="How missing runs execute."),
) -> None:
    """Run every stage that is not cached for every capture in FOLDER."""
    plan = _plan(folder, cache, set_, until)
    outcomes = runner.run_plan(plan, make_executor(executor), force or [], console)
    table = Table("stage", "subject", "status", "seconds", title=f"{plan.folder.name}")
    for o in outcomes:
        table.add_row(o.stage, o.subject, o.status, f"{o.wall_s:.2f}" if o.wall_s else "")
    if outcomes:
        console.print(table)
    counts = {s: sum(o.status == s for o in outcomes) for s in ("computed", "cached", "failed", "skipped")}
    console.print(", ".join(f"{n} {s}" for s, n in counts.items() if n) or "no stages to run")
    console.print(f"outputs: {plan.folder / OUTPUT_DIR}", soft_wrap=True)
    console.print(f"cache:   {plan.cache.root}", soft_wrap=True)
    failures = [o for o in outcomes if o.status == "failed"]
    for o in failures:
        _report(o.error)
    if failures:
        raise typer.Exit(2 if all(isinstance(o.error, InputError) for o in failures) else 1)


@app.command()
def export(
    folder: Path = FolderArg,
    out: Path = typer.Option(..., "--out", help="Folder to write the dataset to."),
    format_: str = typer.Option("native", "--format", help="native, or lerobot (LeRobot v3.0, as well)."),
    keyframes_only: bool = typer.Option(False, "--keyframes-only", help="Only the keyframes."),
    cache: Path | None = CacheOpt,
    set_: list[str] = typer.Option(None, "--set", help="Override a parameter: STAGE.PARAM=VALUE."),
) -> None:
    """Run the pipeline up to the export (what is cached is reused) and copy the dataset to OUT."""
    overrides = parse_set_options(set_ or [])
    overrides.setdefault("export", {}).update(format=format_, keyframes_only=keyframes_only)
    plan = runner.make_plan(folder, cache, overrides, "export", _stage_modules())
    outcomes = runner.run_plan(plan, make_executor("serial"), [], console)
    failures = [o for o in outcomes if o.status == "failed"]
    for o in failures:
        _report(o.error)
    if failures:
        raise typer.Exit(2 if all(isinstance(o.error, InputError) for o in failures) else 1)
    node = plan.node("export", "dataset")
    source = plan.cache.entry_dir("export", node.key) / ENTRY_OUTPUT / "dataset"
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(source, out)
    meta = json.loads((out / "dataset.json").read_text())
    console.print(f"{meta['episodes']} episodes, {meta['frames_total']} frames → {out}", soft_wrap=True)


@app.command()
def train(
    datasets: list[Path] = typer.Argument(
        ..., help="Exported dataset folder(s) (dataset.json, frames.parquet)."
    ),
    out: Path = typer.Option(..., "--out", help="Folder to write the model to."),
    tasks: list[str] = typer.Option(None, "--tasks", help="Train on these tasks only (repeat the option)."),
    epochs: int | None = typer.Option(
        None, "--epochs", help="Passes over the samples (default: a fixed step count)."
    ),
    set_: list[str] = typer.Option(None, "--set", help="A training parameter: train.PARAM=VALUE."),
) -> None:
    """Train one diffusion policy (several tasks: language-conditioned) on exported datasets."""
    from spot_pipeline.params import build_params
    from spot_pipeline.policy.fit import fit
    from spot_pipeline.policy.train import TrainConfig

    overrides = parse_set_options(set_ or [])
    unknown = sorted(set(overrides) - {"train"})
    if unknown:
        raise InputError(None, f"--set {unknown[0]}.…: only train.PARAM=VALUE is accepted here")
    values = dict(overrides.get("train", {}))
    if epochs is not None:
        values["epochs"] = epochs
    config = build_params(TrainConfig, "train", [("--set", values)])
    out.mkdir(parents=True, exist_ok=True)
    rec = open_recording(out / "train.rrd", "model/train")
    try:
        report = fit(list(datasets), out, config, tasks or None, rec)
    finally:
        rec.close()
    console.print(
        f"{report['episodes']} episodes of {', '.join(report['tasks'])}: {report['steps']} steps in "
        f"{report['wall_s']} s → {out / report['checkpoint']}",
        soft_wrap=True,
    )


@app.command()
def evaluate(
    model: Path = typer.Argument(..., help="Model folder (policy.safetensors) or checkpoint file."),
    out: Path | None = typer.Option(None, "--out", help="Folder for the results (default: MODEL/../eval)."),
    tasks: list[str] = typer.Option(None, "--tasks", help="Evaluate these tasks only (repeat the option)."),
    episodes: int | None = typer.Option(None, "--episodes", help="Episodes per table cell."),
    seed: int | None = typer.Option(None, "--seed", help="Seed of the scenes and the noise."),
    modes: list[str] = typer.Option(None, "--mode", help="oracle and/or perception (repeat; default both)."),
    perturbations: list[str] = typer.Option(
        None, "--perturbation", help="none, slip, move-target (repeat; default none and slip)."
    ),
    baseline: Path | None = typer.Option(
        None, "--baseline", help="A model trained on point-tracking trajectories, run as a baseline."
    ),
    datasets: list[Path] = typer.Option(
        None, "--dataset", help="Dataset folder(s) with the meshes and demos (default: the model's)."
    ),
    set_: list[str] = typer.Option(None, "--set", help="An evaluation parameter: evaluate.PARAM=VALUE."),
    workers: int = typer.Option(0, "--workers", help="Episodes run at once (0: one per CPU core)."),
) -> None:
    """Run the policy in closed loop on a simulated Franka Panda; write a table, a chart and recordings."""
    from spot_pipeline.params import build_params
    from spot_pipeline.sim.evaluate import evaluate as run_evaluation
    from stages.evaluate import Params, config_of

    overrides = parse_set_options(set_ or [])
    unknown = sorted(set(overrides) - {"evaluate"})
    if unknown:
        raise InputError(None, f"--set {unknown[0]}.…: only evaluate.PARAM=VALUE is accepted here")
    values = dict(overrides.get("evaluate", {}))
    given = {
        "episodes": episodes,
        "seed": seed,
        "modes": modes or None,
        "perturbations": perturbations or None,
    }
    values.update({k: v for k, v in given.items() if v is not None})
    params = build_params(Params, "evaluate", [("--set", values)])
    model_dir = model if model.is_dir() else model.parent
    out = out or model_dir.parent / "eval"
    config = dataclasses.replace(config_of(params), workers=workers)
    report = run_evaluation(model, out, config, tasks or None, datasets or None, baseline)
    for row in report["overall"]:
        console.print(
            f"{row['method']:>14} {row['mode']:>10} {row['perturbation']:>11}: "
            f"success {100 * row['mean_success']:.0f}% (worst task {100 * row['worst_task_success']:.0f}%), "
            f"constraints kept {100 * row['constraint_compliance']:.0f}%",
            soft_wrap=True,
        )
    console.print(f"{report['wall_s']} s → {out / 'results.md'}", soft_wrap=True)


def _report(error: BaseException | None) -> None:
    if _debug and error is not None:
        traceback.print_exception(error)
    sys.stderr.write(f"error: {error}\n")


@app.command()
def status(
    folder: Path = FolderArg,
    cache: Path | None = CacheOpt,
    set_: list[str] = typer.Option(None, "--set", help="Parameter overrides to compare against."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Each stage per capture: cached, stale (with what changed) or missing."""
    rows = runner.plan_status(_plan(folder, cache, set_))
    if as_json:
        print(json.dumps([dataclasses.asdict(r) for r in rows], indent=2))
        return
    table = Table("stage", "subject", "state", "why", "key")
    for r in rows:
        colour = {"cached": "green", "stale": "yellow", "missing": "red"}[r.state]
        table.add_row(r.stage, r.subject, f"[{colour}]{r.state}", ", ".join(r.reasons), r.key[:12])
    console.print(table if rows else "no stages built yet")


@app.command()
def stages() -> None:
    """The DAG: each stage with its scope, inputs, version and parameters."""
    table = Table("stage", "runs per", "reads", "version", "parameters (defaults)")
    for s in load_pipeline(_stage_modules()):
        params = ", ".join(f"{k}={v!r}" for k, v in dataclasses.asdict(s.default_params()).items())
        table.add_row(
            s.name, s.scope, ", ".join(s.upstream) or ("raw input" if s.reads_raw else "-"), s.version, params
        )
    console.print(table if table.row_count else "no stages built yet")


@app.command()
def inspect(
    folder: Path = FolderArg,
    cache: Path | None = CacheOpt,
    stage: str | None = typer.Option(None, "--stage", help="Only this stage's recordings."),
    save: Path | None = typer.Option(None, "--save", help="Write the merged recording here (.rrd)."),
    spawn: bool = typer.Option(False, "--spawn", help="Open the merged recording in a Rerun viewer."),
) -> None:
    """Merge the Rerun recordings of FOLDER's cached stage runs into one view."""
    plan = _plan(folder, cache)
    if stage is not None and stage not in {n.stage.name for n in plan.nodes}:
        raise InputError(None, f"--stage {stage}: no such stage in this folder's pipeline")
    paths = runner.recordings(plan, stage)
    if not paths:
        raise InputError(folder, "nothing recorded yet: run `spot-pipeline run` first")
    if save is None and not spawn:
        save = plan.folder / OUTPUT_DIR / "recording.rrd"
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
    chunks = merge_recordings(paths, save, spawn)
    console.print(f"{len(paths)} recordings, {chunks} chunks" + (f" → {save}" if save else ""))


def _size(text: str, option: str) -> tuple[int, int]:
    try:
        w, h = parse_size(text)
    except ValueError:
        raise InputError(None, f"{option} {text}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if w < 16 or h < 16:
        raise InputError(None, f"{option} {text}: too small")
    return w, h


def _synth_task(task: str, objects: str) -> tuple[str, str]:
    """The synth task's name and the manifest's object mode; `ycb --objects S,T` is the task ycb:S,T."""
    from spot_pipeline.synth.tasks import YCB_TASK_PREFIX, task_spec

    if task == "ycb":
        if "," not in objects:
            raise InputError(None, "synth ycb: needs --objects SOURCE,TARGET (e.g. tomato_soup_can,bowl)")
        task, objects = YCB_TASK_PREFIX + objects, "scan"
    try:
        task_spec(task)
    except ValueError as exc:
        raise InputError(None, f"synth {task}: {exc}") from None
    return task, objects


@app.command()
def synth(
    task: str = typer.Argument(
        ...,
        help="mug-on-coaster, plant-in-vase, pour-water, plate-into-oven, or ycb (with --objects "
        "SOURCE,TARGET) or ycb:SOURCE,TARGET: pick one YCB object up and put it on another.",
    ),
    out: Path = typer.Option(..., "--out", help="Folder to write (created)."),
    demos: int = typer.Option(3, "--demos", min=0, help="Number of demonstrations."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the output is deterministic for it."),
    fmt: str = typer.Option("stray", "--format", help="stray (folder) or r3d (Record3D file)."),
    rgb_size: str = typer.Option("640x480", "--rgb-size", help="RGB resolution (the apps: 1920x1440)."),
    depth_size: str = typer.Option("256x192", "--depth-size", help="LiDAR depth resolution."),
    fps: float = typer.Option(30.0, "--fps", min=1.0),
    duration: float | None = typer.Option(None, "--duration", help="Seconds per demo (default: natural)."),
    scan_frames: int = typer.Option(150, "--scan-frames", min=10, help="Frames per object scan."),
    static_camera: bool = typer.Option(False, "--static-camera", help="A phone on a tripod."),
    objects: str = typer.Option(
        "scan",
        "--objects",
        help="Manifest objects as 'scan' captures or 'mesh' files; for the task ycb: SOURCE,TARGET, two YCB "
        "objects (e.g. 005_tomato_soup_can,024_bowl), given as scans.",
    ),
    drift_mm: float = typer.Option(4.0, "--drift-mm", help="Odometry drift reached by the end of a capture."),
    drift_deg: float = typer.Option(0.25, "--drift-deg", help="Rotational odometry drift by the end."),
    slip: str | None = typer.Option(
        None, "--slip", help="SHARE,DEG,M: the source jumps in the hand at that share of the held phase."
    ),
    look_away: str | None = typer.Option(
        None, "--look-away", help="SHARE,FRAMES: the phone turns away from the scene at that share of a demo."
    ),
    rrd: bool = typer.Option(False, "--rrd", help="Also log the scene to OUT/synth.rrd."),
    realism: str = typer.Option(
        "phone",
        "--realism",
        help="phone: exposure and white-balance drift, highlights, textures, motion blur, rolling shutter, "
        "the apps' bitrates, LiDAR edge smoothing and dropouts, distractors, a wrapping hand. "
        "none: the easy case.",
    ),
    distractors: int | None = typer.Option(
        None,
        "--distractors",
        min=0,
        help="Objects on the table the task does not use (default: 1-2 with phone).",
    ),
) -> None:
    """Write synthetic iPhone demonstrations with ground truth, ready for `spot-pipeline run`."""
    from spot_pipeline.synth.generate import FORMATS, REALISM, SynthConfig, generate

    if task == "clutter":
        return _synth_clutter(out, seed, fmt, rgb_size, depth_size, fps, duration, realism)
    task, objects = _synth_task(task, objects)
    if fmt not in FORMATS:
        raise InputError(None, f"--format {fmt}: expected one of {', '.join(FORMATS)}")
    if objects not in ("scan", "mesh"):
        raise InputError(None, f"--objects {objects}: expected scan or mesh")
    if realism not in REALISM:
        raise InputError(None, f"--realism {realism}: expected one of {', '.join(REALISM)}")
    config = SynthConfig(
        task=task,
        demos=demos,
        seed=seed,
        fmt=fmt,
        rgb_size=_size(rgb_size, "--rgb-size"),
        depth_size=_size(depth_size, "--depth-size"),
        fps=fps,
        duration=duration,
        scan_frames=scan_frames,
        static_camera=static_camera,
        objects=objects,
        rrd=rrd,
        drift_m=drift_mm / 1000.0,
        drift_deg=drift_deg,
        slip=_numbers(slip, "--slip", 3),
        look_away=_numbers(look_away, "--look-away", 2),
        realism=realism,
        distractors=distractors,
    )
    if config.look_away is not None:
        config.look_away = (config.look_away[0], int(config.look_away[1]))
    summary = generate(config, out)
    console.print(f"wrote {len(summary['captures'])} captures to {out}; run: spot-pipeline run {out}")


def _numbers(text: str | None, option: str, count: int) -> tuple[float, ...] | None:
    """Comma-separated numbers of an option, or None when it is not given."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise InputError(None, f"{option} {text}: expected {count} comma-separated numbers")
    return values


def _synth_clutter(
    out: Path, seed: int, fmt: str, rgb_size: str, depth_size: str, fps: float, duration, realism: str
) -> None:
    """`synth clutter`: one capture of a settled cluttered table, with box prompts in the manifest."""
    from spot_pipeline.synth.clutter import ClutterConfig, generate_clutter

    try:
        config = ClutterConfig(
            seed=seed,
            fmt=fmt,
            rgb_size=_size(rgb_size, "--rgb-size"),
            depth_size=_size(depth_size, "--depth-size"),
            fps=fps,
            realism=realism,
            **({} if duration is None else {"duration": duration}),
        )
    except ValueError as exc:
        raise InputError(None, f"synth clutter: {exc}") from None
    summary = generate_clutter(config, out)
    tags = ", ".join(f"{name} {tag}" for name, tag in summary["objects"].items())
    console.print(f"wrote {summary['capture']} to {out} ({tags}); run: spot-pipeline run {out}")


BENCHMARKS = (
    "cache",
    "synth",
    "ingest",
    "reconstruct",
    "segment",
    "track",
    "export",
    "train",
    "predict",
    "evaluate",
)


@app.command()
def bench(
    name: str = typer.Argument("cache", help=f"Which benchmark: {', '.join(BENCHMARKS)}."),
    out: Path | None = typer.Option(None, "--out", help="Also write the JSON result here."),
    realism: str = typer.Option("phone", "--realism", help="track/export/train: images, phone or none."),
    meshes: str = typer.Option(
        "scan", "--meshes", help="track/export/train: meshes from the scans (scan) or true ones."
    ),
    easy: bool = typer.Option(
        True,
        "--easy/--no-easy",
        help="track, export, train: also run the easy case (none/exact) beside, for comparison.",
    ),
    methods: str | None = typer.Option(None, "--methods", help="track: comma-separated tracking methods."),
    tasks: str | None = typer.Option(None, "--tasks", help="track, export: comma-separated tasks."),
    demos: int = typer.Option(3, "--demos", min=1, help="track, export: demos per task."),
    workdir: Path | None = typer.Option(
        None, "--workdir", help="track/export/train: keep the demos here, reused next run."
    ),
    scenarios: str | None = typer.Option(
        None, "--scenarios", help="reconstruct: comma-separated scenarios (default: all)."
    ),
) -> None:
    """Run a benchmark and print its JSON result."""
    if name not in BENCHMARKS:
        raise InputError(None, f"bench {name}: unknown benchmark (known: {', '.join(BENCHMARKS)})")
    if realism not in ("phone", "none"):
        raise InputError(None, f"--realism {realism}: expected phone or none")
    if meshes not in ("scan", "exact"):
        raise InputError(None, f"--meshes {meshes}: expected scan or exact")
    if name == "cache":
        from spot_pipeline.bench.cache import bench_cache

        result = bench_cache()
    elif name == "synth":
        from spot_pipeline.bench.synth import bench_synth

        result = bench_synth()
    elif name == "ingest":
        from spot_pipeline.bench.ingest import bench_ingest

        result = bench_ingest()
    elif name == "reconstruct":
        from spot_pipeline.bench.reconstruct import SCENARIOS, bench_reconstruct
        from spot_pipeline.bench.reconstruct import table as reconstruct_table

        chosen = scenarios.split(",") if scenarios else list(SCENARIOS)
        unknown = [s for s in chosen if s not in SCENARIOS]
        if unknown:
            raise InputError(
                None, f"--scenarios {scenarios}: unknown {', '.join(unknown)} (known: {', '.join(SCENARIOS)})"
            )
        result = bench_reconstruct(scenarios=chosen)
        Console(stderr=True).print(reconstruct_table(result))
    elif name == "segment":
        from spot_pipeline.bench.segment import bench_segment

        result = bench_segment()
    elif name == "track":
        from spot_pipeline.bench.track import METHODS, TASK_SET, bench_track, table

        settings = _bench_settings(realism, meshes, easy)
        chosen = tuple(methods.split(",")) if methods else METHODS
        unknown = [m for m in chosen if m not in METHODS]
        if unknown:
            raise InputError(
                None, f"--methods {methods}: unknown {', '.join(unknown)} (known: {', '.join(METHODS)})"
            )
        task_list = _task_list(tasks) if tasks else TASK_SET
        result = bench_track(demos, methods=chosen, tasks=task_list, settings=settings, workdir=workdir)
        Console(stderr=True).print(table(result))
    elif name == "export":
        from spot_pipeline.bench.export import bench_export
        from spot_pipeline.bench.export import table as export_table

        export_tasks = {"tasks": _task_list(tasks)} if tasks else {}
        settings = _bench_settings(realism, meshes, easy)
        result = bench_export(demos, settings=settings, workdir=workdir, **export_tasks)
        Console(stderr=True).print(export_table(result))
    elif name == "predict":
        from spot_pipeline.bench.predict import bench_predict

        result = bench_predict()
    elif name == "evaluate":
        from spot_pipeline.bench.evaluate import WORKDIR, bench_evaluate

        result = bench_evaluate()
        Console(stderr=True).print((WORKDIR / "eval" / "results.md").read_text())
    else:
        from spot_pipeline.bench.train import bench_train
        from spot_pipeline.bench.train import table as train_table

        settings = _bench_settings(realism, meshes, easy)
        result = bench_train(workdir, settings=settings)
        Console(stderr=True).print(train_table(result))
    from spot_pipeline.bench.provenance import provenance

    result["provenance"] = provenance()
    text = json.dumps(result, indent=2)
    if out is not None:
        out.write_text(text + "\n")
    print(text)


def _bench_settings(realism: str, meshes: str, easy: bool) -> tuple[tuple[str, str], ...]:
    """The (realism, meshes) settings a benchmark runs: the chosen one, and the easy case beside it."""
    from spot_pipeline.bench.track import EASY

    return ((realism, meshes),) + ((EASY,) if easy and (realism, meshes) != EASY else ())


def main() -> None:
    """Console entry point: one clear line and exit code 2 for bad input (tracebacks with --debug)."""
    global _debug
    _debug = "--debug" in sys.argv
    sys.argv = [a for a in sys.argv if a != "--debug"]
    try:
        app()
    except InputError as exc:
        if _debug:
            raise
        sys.stderr.write(f"error: {exc}\n")
        sys.exit(2)
    except StageError as exc:
        _report(exc)
        sys.exit(1)
