"""``sidp-data store ...``: info, publish, verify, push, pull (thin: each calls one function
of ``sidp_data.share``). Registered on ``sidp_data.cli.store_app`` when imported.

A location is a store folder or an fsspec URL (``s3://``, ``gs://``, ``http(s)://``,
``file://``). For S3-compatible servers give ``--endpoint-url`` or set
``AWS_ENDPOINT_URL`` (or ``FSSPEC_S3_ENDPOINT_URL``); credentials come from the usual
AWS variables or profile; ``--anon`` reads a public bucket.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from sidp_data.cli import cli_errors, console, out, store_app

ENDPOINT_HELP = "S3-compatible endpoint, e.g. http://127.0.0.1:9000 (default: $AWS_ENDPOINT_URL or $FSSPEC_S3_ENDPOINT_URL)."
ANON_HELP = "Read a public bucket without credentials."


def storage_options(location: str, endpoint_url: str | None = None, anon: bool = False) -> dict | None:
    """fsspec options for a location from the CLI's flags and the environment."""
    if "://" not in str(location) or str(location).startswith("file://"):
        if endpoint_url or anon:
            raise ValueError("--endpoint-url and --anon apply to remote URLs (s3://, gs://)")
        return None
    protocol = str(location).split("://", 1)[0]
    opts: dict = {}
    if protocol in ("s3", "s3a"):
        endpoint = endpoint_url or os.environ.get("FSSPEC_S3_ENDPOINT_URL") or os.environ.get("AWS_ENDPOINT_URL_S3") \
            or os.environ.get("AWS_ENDPOINT_URL")
        if endpoint:
            opts["client_kwargs"] = {"endpoint_url": endpoint}
        if anon:
            opts["anon"] = True
    elif endpoint_url:
        raise ValueError(f"--endpoint-url applies to s3:// URLs, not {protocol}://")
    elif anon and protocol in ("gs", "gcs"):
        opts["token"] = "anon"
    return opts or None


def _status_progress(status, verb: str):
    def progress(done, total, done_bytes, total_bytes):
        status.update(f"{verb} {done}/{total} files, {done_bytes / 1e6:.1f}/{total_bytes / 1e6:.1f} MB")

    return progress


def _print_problems(problems) -> None:
    for p in problems:
        out.print(f"  {p}", highlight=False, markup=False, soft_wrap=True)


def print_store_info(location, options: dict | None = None) -> None:
    """What ``store info`` prints: format, build, scenes with counts and sizes, stages."""
    from sidp_data.store import Store

    store = Store.open(location, storage_options=options)
    info = store.summary()
    man = store.manifest()
    out.print(f"[bold]{info['url']}[/bold]  {info['format']}  (sidp {info['tool_version']}, built {info['created_utc']})",
              highlight=False)
    if man is not None:
        out.print(f"published: manifest sha256 {man.sha256}  ({info['n_files']} files)", highlight=False)
    else:
        out.print("not published (a working store: `sidp-data store publish` makes it shareable)", highlight=False)
    if info.get("derived_from"):
        d = info["derived_from"]
        out.print(f"partial copy of {d.get('url')} (manifest {str(d.get('manifest_sha256'))[:12]})", highlight=False)
    per_scene = _scene_sizes(store, man)
    t = Table("scene", "layout", "episodes", "frames", "starts", "image", "depth (m)", "sources", "stage outputs", "MB")
    t.columns[0].no_wrap = t.columns[8].no_wrap = True
    for r in info["scenes"]:
        kinds = ", ".join(sorted({src["kind"] for src in r["sources"]})) or "-"
        size, has = per_scene.get(r["scene_id"], (0, []))
        t.add_row(r["scene_id"], r["layout"], str(r["n_episodes"]), str(r["n_frames"]), str(r["n_starts"]),
                  f"{r['image_width_px']}x{r['image_height_px']}", f"{r['depth_median_m']:.2f}", kinds,
                  ", ".join(has) or "-", f"{size / 1e6:.1f}")
    out.print(t)
    out.print(f"{len(info['scenes'])} scenes, {info['n_starts']} starts, {info['size_bytes'] / 1e6:.1f} MB")
    for name, st in info["stages"].items():
        out.print(f"stage {name}: config sha256 {st['config_sha256'][:12]}  {st['config']}", highlight=False)


def _scene_sizes(store, man) -> dict[str, tuple[int, list[str]]]:
    """Per scene: bytes (scene group + goal table) and which stage outputs it holds."""
    from sidp_data.share import _scene_of, local_files

    if man is not None:
        sizes = {rel: size for rel, (size, _) in man.entries.items()}
    else:
        sizes = {rel: (store.root / rel).stat().st_size for rel in local_files(store.root)}
    out_: dict[str, list] = {}
    for rel, size in sizes.items():
        sid = _scene_of(rel)
        if sid is None:
            continue
        entry = out_.setdefault(sid, [0, set()])
        entry[0] += size
        parts = rel.split("/")
        if parts[0] == "goals":
            entry[1].add("goals")
        elif parts[2] in ("esdf", "nav", "geodesic") and rel.endswith("zarr.json"):
            entry[1].add(parts[2])
    order = ["esdf", "nav", "geodesic", "goals"]
    return {sid: (v[0], [k for k in order if k in v[1]]) for sid, v in out_.items()}


@store_app.command("info")
@cli_errors
def store_info(
    store: str = typer.Argument(..., help="Store folder or URL (s3://, gs://, http(s)://, file://)."),
    endpoint_url: Optional[str] = typer.Option(None, help=ENDPOINT_HELP),
    anon: bool = typer.Option(False, help=ANON_HELP),
):
    """Format version, scenes, counts and sizes of a store, whether it is published, and how it was built."""
    print_store_info(store, storage_options(store, endpoint_url, anon))


@store_app.command("publish")
@cli_errors
def store_publish(
    store: Path = typer.Argument(..., help="Local store folder (a working store)."),
    to: Optional[Path] = typer.Option(None, help="Publish a copy here and leave STORE writable."),
    overwrite: bool = typer.Option(False, help="With --to: replace a store already there."),
):
    """Check the store, write its manifest (path, size, sha256 of every file) last, and make it read-only."""
    from sidp_data.share import VerifyError, publish

    try:
        with console.status("publishing") as status:
            rep = publish(store, to=to, overwrite=overwrite, progress=_status_progress(status, "hashing"))
    except VerifyError as err:
        _print_problems(err.problems)
        raise
    if rep.already:
        out.print(f"{rep.root} is already published (manifest sha256 {rep.manifest_sha256})", highlight=False)
        return
    for rel in rep.removed_leftovers:
        console.print(f"[yellow]removed[/yellow] {rel} (left by a killed stage)", highlight=False)
    out.print(f"published {rep.root}: {rep.n_files} files, {rep.n_bytes / 1e6:.1f} MB, manifest sha256 "
              f"{rep.manifest_sha256}", highlight=False)


@store_app.command("verify")
@cli_errors
def store_verify(
    store: str = typer.Argument(..., help="Store folder or URL."),
    scene: Optional[list[str]] = typer.Option(None, help="Check only this scene's files (and the root files); repeatable."),
    endpoint_url: Optional[str] = typer.Option(None, help=ENDPOINT_HELP),
    anon: bool = typer.Option(False, help=ANON_HELP),
):
    """Check every file against the manifest and the store against its schemas; list each mismatch by path."""
    from sidp_data.share import verify

    with console.status("verifying") as status:
        rep = verify(store, scenes=scene or None, storage_options=storage_options(store, endpoint_url, anon),
                     progress=_status_progress(status, "hashing"))
    if rep.ok:
        out.print(f"ok: {rep.location}: {rep.n_files} files, {rep.n_bytes / 1e6:.1f} MB match the manifest "
                  f"({rep.mb_per_s:.0f} MB/s)", highlight=False)
        return
    _print_problems(rep.problems)
    console.print(f"[red]error:[/red] {rep.location}: {len(rep.problems)} problem(s)", highlight=False, soft_wrap=True)
    raise typer.Exit(1)


@store_app.command("push")
@cli_errors
def store_push(
    store: Path = typer.Argument(..., help="Published local store folder."),
    url: str = typer.Argument(..., help="Destination: s3://bucket/path, gs://..., file://... or a folder."),
    overwrite: bool = typer.Option(False, help="Replace a store already at URL."),
    endpoint_url: Optional[str] = typer.Option(None, help=ENDPOINT_HELP),
    workers: int = typer.Option(16, min=1, help="Concurrent uploads."),
):
    """Upload a published store; every file is re-hashed on the way and the manifest goes last."""
    from sidp_data.share import VerifyError, push

    try:
        with console.status("pushing") as status:
            rep = push(store, url, overwrite=overwrite, storage_options=storage_options(url, endpoint_url),
                       workers=workers, progress=_status_progress(status, "uploaded"))
    except VerifyError as err:
        _print_problems(err.problems)
        raise
    out.print(f"pushed {rep.n_files} files, {rep.n_bytes / 1e6:.1f} MB to {rep.dest} in {rep.seconds:.1f} s "
              f"({rep.mb_per_s:.1f} MB/s); manifest sha256 {rep.manifest_sha256}", highlight=False)


@store_app.command("pull")
@cli_errors
def store_pull(
    url: str = typer.Argument(..., help="Published store: URL or folder."),
    dest: Path = typer.Argument(..., help="Local folder to create."),
    scene: Optional[list[str]] = typer.Option(None, help="Pull only this scene (repeatable): a valid smaller store."),
    overwrite: bool = typer.Option(False, help="Replace a store already at DEST."),
    expect_sha256: Optional[str] = typer.Option(None, help="Refuse unless the manifest's sha256 is this (pin a publication)."),
    endpoint_url: Optional[str] = typer.Option(None, help=ENDPOINT_HELP),
    anon: bool = typer.Option(False, help=ANON_HELP),
    workers: int = typer.Option(16, min=1, help="Concurrent downloads."),
):
    """Download a published store (or some scenes), verifying every file; run again to resume."""
    from sidp_data.share import VerifyError, pull

    try:
        with console.status("pulling") as status:
            rep = pull(url, dest, scenes=scene or None, storage_options=storage_options(url, endpoint_url, anon),
                       overwrite=overwrite, workers=workers, progress=_status_progress(status, "pulled"),
                       expect_manifest_sha256=expect_sha256)
    except VerifyError as err:
        _print_problems(err.problems)
        raise
    resumed = f", {rep.n_skipped} already there" if rep.n_skipped else ""
    out.print(f"pulled {len(rep.scenes)} scenes, {rep.n_files} files, {rep.n_bytes / 1e6:.1f} MB into {rep.dest} "
              f"({rep.n_transferred} transferred{resumed}) in {rep.seconds:.1f} s ({rep.mb_per_s:.1f} MB/s)", highlight=False)
