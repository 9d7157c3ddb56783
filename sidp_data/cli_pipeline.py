"""``sidp-data run RECIPE``: a pipeline recipe, on a process pool or on Ray (``sidp_data.pipeline``)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from sidp_data.cli import app, cli_errors, console, out

MAX_WARNINGS_SHOWN = 20


@app.command("run")
@cli_errors
def run_cmd(
    recipe: Path = typer.Argument(..., help="Recipe file, e.g. pipelines/demo.toml (the .toml may be left out)."),
    executor: str = typer.Option("local", help="local (a process pool) or ray."),
    workers: Optional[int] = typer.Option(None, help="Scenes built at once (local pool size, or CPUs of a local Ray); "
                                                     "default: the CPU count."),
    address: Optional[str] = typer.Option(None, help="Ray cluster to join ('auto', 'ray://head:10001'); default: "
                                                     "start a local Ray instance."),
    allow_partial: bool = typer.Option(False, help="Publish the scenes that succeeded when some failed."),
    store: Optional[Path] = typer.Option(None, help="Publish here instead of the recipe's [pipeline] store."),
    work_dir: Optional[Path] = typer.Option(None, help="Staging folder instead of the recipe's [pipeline] work_dir."),
    overwrite: bool = typer.Option(False, help="Replace a store at the target that another recipe or command built."),
):
    """Run a recipe: synth or import, build-esdf, sample-goals per scene, then publish one store.

    Scenes are independent tasks: a failing scene does not stop the others, and a re-run
    skips scenes already built with the same config (an interrupted run resumes)."""
    _run(recipe, executor, workers, address, allow_partial, store, work_dir, overwrite)


def _run(recipe, executor, workers, address, allow_partial, store, work_dir, overwrite) -> None:
    from sidp_data.pipeline import load_recipe, run_pipeline

    if executor not in ("local", "ray"):
        raise ValueError(f"--executor must be local or ray, got {executor!r}")
    if address and executor != "ray":
        raise ValueError("--address applies to --executor ray")
    rec = load_recipe(recipe).with_paths(store=store, work_dir=work_dir)
    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("{task.fields[failed]}"), TimeElapsedColumn(), TextColumn("ETA"),
                        TimeRemainingColumn(), console=console, transient=False)
    state = {"task": None}

    def on_status(text: str):
        if state["task"] is None:
            status.update(escape(text))

    def on_start(n: int):
        status.stop()
        progress.start()
        state["task"] = progress.add_task(f"{escape(rec.name)}: scenes", total=n, failed="")

    def on_result(res):
        n_failed = sum(1 for r in results if r.status == "failed") + (res.status == "failed")
        results.append(res)
        progress.update(state["task"], advance=1, failed=f"[red]{n_failed} failed[/red]" if n_failed else "")

    results: list = []
    status = console.status(f"{escape(rec.name)}: starting")
    status.start()
    try:
        rep = run_pipeline(rec, executor=executor, workers=workers, address=address,
                           allow_partial=True if allow_partial else None, overwrite=overwrite,
                           on_start=on_start, on_result=on_result, on_status=on_status)
    except KeyboardInterrupt:
        progress.stop()
        status.stop()
        done = sum(1 for r in results if r.status != "failed")
        console.print(f"[yellow]interrupted:[/yellow] {done} scenes are finished in {escape(str(rec.work_dir))}; "
                      "run the same command again to resume", highlight=False, soft_wrap=True)
        raise typer.Exit(130) from None
    finally:
        progress.stop()
        status.stop()
    _print_report(rep)
    if not rep.ok:
        raise typer.Exit(1)


def _print_report(rep) -> None:
    warns = [f"{sid}: {w}" if not w.startswith(sid) else w for sid, r in rep.results.items() for w in r.warnings]
    for w in warns[:MAX_WARNINGS_SHOWN]:
        console.print(f"[yellow]warning:[/yellow] {escape(w)}", highlight=False, soft_wrap=True)
    if len(warns) > MAX_WARNINGS_SHOWN:
        console.print(f"[yellow]warning:[/yellow] ... and {len(warns) - MAX_WARNINGS_SHOWN} more "
                      f"(every scene's in {rep.recipe.work_dir}/scenes/<scene>/done.json)", highlight=False)
    if rep.failed:
        t = Table("scene", "reason", title=f"{len(rep.failed)} failed scenes", title_style="bold red")
        for sid in rep.failed:
            t.add_row(escape(sid), escape(rep.results[sid].reason))
        out.print(t)
    n = len(rep.results)
    secs = rep.timings_s.get("scenes", 0.0)
    rate = len(rep.built) / secs * 60 if secs > 0 and rep.built else 0.0
    out.print(f"{n} scenes: {len(rep.built)} built, {len(rep.skipped)} already built (skipped), {len(rep.failed)} failed "
              f"in {rep.timings_s.get('total', 0.0):.1f} s"
              + (f" ({rate:.1f} built scenes/min, {rep.executor}, {rep.workers} workers)" if rate else ""), highlight=False)
    if rep.up_to_date:
        out.print(f"store {rep.store} is up to date (same scenes, same configs): nothing rewritten", highlight=False)
    elif rep.store is not None:
        out.print(f"published {rep.store} ({n - len(rep.failed)} scenes)", highlight=False)
    if rep.failed and rep.store is not None:
        console.print(f"[yellow]warning:[/yellow] published without {len(rep.failed)} failed scenes: "
                      f"{escape(', '.join(rep.failed))}", highlight=False, soft_wrap=True)
    elif rep.failed:
        console.print(f"[red]error:[/red] {len(rep.failed)} of {n} scenes failed; nothing published. Fix them and run "
                      "again (finished scenes are kept), or publish the rest with --allow-partial",
                      highlight=False, soft_wrap=True)
