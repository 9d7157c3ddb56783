"""``sidp-data``: thin Typer commands; each parses options, builds a config and calls one stage."""

from __future__ import annotations

import functools
import sys
import warnings
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from sidp_data.errors import SidpError

app = typer.Typer(no_args_is_help=True, add_completion=False, help="Build and inspect SIDP scene stores.")
store_app = typer.Typer(no_args_is_help=True, add_completion=False, help="Inspect scene stores.")
app.add_typer(store_app, name="store")
console = Console(stderr=True, width=None if Console(stderr=True).is_terminal else 140)
out = Console(width=None if Console().is_terminal else 140)

# zarr warns that consolidated metadata is not in the v3 spec on every consolidate/open;
# we consolidate per scene on purpose (fewer reads remotely), so the warning is noise.
warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")


def cli_errors(fn):
    """Bad input -> one line on stderr and exit 1; bad options -> exit 2. No traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SidpError as err:
            # escape: a message may hold brackets (pip install 'sidp[ray]') that rich would eat.
            console.print(f"[red]error:[/red] {escape(str(err))}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except ValueError as err:
            console.print(f"[red]invalid option:[/red] {escape(str(err))}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper


def _range(text: str, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{name} must be 'LO,HI', got {text!r}") from None
    return lo, hi


@app.command()
@cli_errors
def synth(
    out_dir: Path = typer.Argument(..., help="Folder to write interndata/, meshes/ and ground_truth/ into."),
    scenes: int = typer.Option(2, help="Number of scenes."),
    episodes_per_scene: int = typer.Option(3, help="Expert episodes per scene."),
    seed: int = typer.Option(0, help="Seed: the same seed writes the same files."),
    layout: str = typer.Option("v0.5", help="InternData-N1 layout: v0.5 (current) or v0.1 (legacy trajectory folders)."),
    path_length_m: str = typer.Option("3,7", help="Range of expert path lengths, 'LO,HI' metres."),
):
    """Procedural multi-room scenes in the InternData-N1 layout, with meshes (OBJ, GLB, USD) and ground truth."""
    from sidp_data.synth import SynthConfig, synthesize

    cfg = SynthConfig(scenes=scenes, episodes_per_scene=episodes_per_scene, seed=seed, layout=layout,
                      path_length_m=_range(path_length_m, "--path-length-m"))
    with console.status("rendering scenes") as status:
        summaries = synthesize(out_dir, cfg, progress=lambda s, e: status.update(f"rendering {s} episode {e}"))
    t = Table("scene", "footprint (m)", "primitives", "episodes", "frames", title=f"wrote {out_dir}")
    for s in summaries:
        t.add_row(s["scene_id"], "{:.1f} x {:.1f}".format(*s["footprint_m"]), str(s["primitives"]),
                  str(s["episodes"]), str(s["frames"]))
    out.print(t)


@app.command("import-episodes")
@cli_errors
def import_episodes_cmd(
    source_dir: Path = typer.Argument(..., help="InternData-N1 root (v0.5 or v0.1 layout), or a `synth` output folder."),
    store: Path = typer.Option(..., "--store", help="Store folder to create."),
    start_every: int = typer.Option(0, help="0: each episode's first frame is a start; K: every K-th frame."),
    depth_scale: float = typer.Option(10000.0, help="Raw depth units per metre (InternData-N1: 10000)."),
    no_depth_check: bool = typer.Option(False, help="Skip the check that refuses wrongly scaled depth."),
    extrinsic_axes: str = typer.Option("opengl", help="Camera axes of observation.camera_extrinsic: opengl or opencv."),
    mesh_root: Optional[Path] = typer.Option(None, help="Folder of scene meshes (<scene>/*.obj|glb|usd...); default SOURCE/meshes if present."),
    image_side: int = typer.Option(224, help="Letterbox RGB and depth to this square (NavDP: 224); 0 keeps the native size."),
    scene: Optional[list[str]] = typer.Option(None, help="Only this scene id (<group>__<scene>), repeatable."),
    overwrite: bool = typer.Option(False, help="Replace an existing store."),
):
    """Read episodes and write reusable start observations (RGB memory, depth, K, poses, expert path) to a new store."""
    from sidp_data.ingest import ImportConfig, import_episodes

    cfg = ImportConfig(start_every=start_every, depth_scale_per_m=depth_scale, check_depth_scale=not no_depth_check,
                       extrinsic_axes=extrinsic_axes, mesh_root=str(mesh_root) if mesh_root else None,
                       image_side_px=image_side)
    with console.status("importing") as status:
        rep = import_episodes(source_dir, store, cfg, overwrite=overwrite, scenes=scene,
                              progress=lambda s, e, n: status.update(f"importing {s} episode {e} ({n} frames)"))
    for w in rep.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}", highlight=False, soft_wrap=True)
    out.print(f"imported {rep.scenes} scenes, {rep.episodes} episodes, {rep.frames} frames -> {rep.starts} starts "
              f"in {rep.seconds:.1f} s ({rep.frames_per_s:.0f} frames/s) into {store}")


def _floats(text: str, n: int, name: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise ValueError(f"{name} takes {n} comma-separated numbers, got {text!r}")
    return vals


@app.command("build-esdf")
@cli_errors
def build_esdf_cmd(
    store: Path = typer.Option(..., "--store", help="Store folder."),
    scene: Optional[list[str]] = typer.Option(None, help="Scene id (repeatable); default all scenes."),
    mesh: Optional[Path] = typer.Option(None, help="Mesh to build from (OBJ, PLY, GLB/GLTF, USD); one --scene."),
    pointcloud: Optional[Path] = typer.Option(None, help="InternData-N1 pointcloud.ply to build from; one --scene."),
    voxel_size_m: float = typer.Option(0.05, help="Voxel edge, metres."),
    margin_m: float = typer.Option(0.5, help="Free margin around the source's bounds, metres."),
    max_voxels: int = typer.Option(200_000_000, help="Refuse volumes with more voxels than this."),
    bounds: Optional[str] = typer.Option(None, help="Volume bounds 'xmin,ymin,zmin,xmax,ymax,zmax' in metres (world)."),
    robot_radius_m: float = typer.Option(0.25, help="Robot radius: traversable = clearance >= radius."),
    band_m: str = typer.Option("0.3,1.5", help="Height band 'LO,HI' (m) for clearance; LO must exceed the robot radius."),
    seed_point: Optional[list[str]] = typer.Option(None, help="A free point 'x,y,z' (m, world), repeatable."),
    no_start_seeds: bool = typer.Option(False, help="Do not use the store's camera poses and expert paths as free seeds."),
    preview: Optional[Path] = typer.Option(None, help="Write a PNG top view (ESDF slice, traversable, starts)."),
):
    """Build ESDF volumes and navigation maps (clearance, traversable, islands) into a store."""
    from sidp_data.maps import MapsConfig, build_esdf

    lo, hi = _floats(band_m, 2, "--band-m")
    cfg = MapsConfig(voxel_size_m=voxel_size_m, margin_m=margin_m, max_voxels=max_voxels,
                     bounds_m=_floats(bounds, 6, "--bounds") if bounds else None, robot_radius_m=robot_radius_m,
                     band_min_m=lo, band_max_m=hi, seed_points_m=tuple(_floats(p, 3, "--seed-point") for p in seed_point or ()),
                     use_start_seeds=not no_start_seeds)
    with console.status("building ESDF"):
        rep = build_esdf(store, cfg, scenes=scene, mesh=mesh, pointcloud=pointcloud, preview=preview)
    t = Table("scene", "voxels", "seconds", "seeds", "traversable cells", "islands")
    for sid in rep.scenes:
        st = rep.stats[sid]
        t.add_row(sid, f"{st.get('n_voxels', 0):,}", f"{st['seconds']:.2f}", f"{st['n_seeds']} ({st['seed_source']})",
                  str(st["traversable_cells"]), str(st["islands"]))
    out.print(t)
    for p in rep.previews:
        out.print(f"wrote {p}")


def _mix(text: str) -> tuple[tuple[str, float], ...]:
    try:
        pairs = [kv.split("=") for kv in text.split(",")]
        return tuple((k.strip(), float(v)) for k, v in pairs)
    except ValueError:
        raise ValueError(f"--mix must look like 'easy=0.4,medium=0.4,hard=0.2', got {text!r}") from None


def _bins(text: str) -> tuple[tuple[str, float, float], ...]:
    try:
        out = []
        for item in text.split(","):
            name, rng = item.split("=")
            lo, hi = rng.split(":")
            out.append((name.strip(), float(lo), float(hi) if hi.strip() not in ("", "inf") else float("inf")))
        return tuple(out)
    except ValueError:
        raise ValueError(f"--bins-m must look like 'easy=1:3,medium=3:6,hard=6:inf', got {text!r}") from None


@app.command("sample-goals")
@cli_errors
def sample_goals_cmd(
    store: Path = typer.Option(..., "--store", help="Store folder (with navigation maps: run build-esdf first)."),
    scene: Optional[list[str]] = typer.Option(None, help="Scene id (repeatable); default all scenes."),
    seed: int = typer.Option(0, help="Seed: the same seed gives identical goal tables."),
    goals_per_start: int = typer.Option(16, help="Point goals per start."),
    mix: str = typer.Option("easy=0.4,medium=0.4,hard=0.2", help="Share of point goals per difficulty."),
    bins_m: str = typer.Option("easy=1:3,medium=3:6,hard=6:inf", help="Geodesic distance bins (m) of each difficulty."),
    min_geodesic_m: float = typer.Option(1.0, help="Shortest geodesic distance of a point goal."),
    max_geodesic_m: float = typer.Option(30.0, help="Longest geodesic distance of a point goal."),
    detour_promote_ratio: float = typer.Option(1.5, help="Pairs with geodesic/Euclidean >= this move up one difficulty."),
    agnostic_per_start: int = typer.Option(4, help="Goal-agnostic goals per start (+-60 deg, 3-5 m)."),
    strict_quotas: bool = typer.Option(False, help="Fail (store unchanged) when a scene cannot fill a difficulty."),
    preview_dir: Optional[Path] = typer.Option(None, help="Write one PNG per scene: traversable map, starts, goals, fans."),
):
    """Sample point goals with difficulty labels, goal-agnostic goals and per-goal geodesic distance fields."""
    from sidp_data.goals import GoalConfig, sample_goals

    cfg = GoalConfig(goals_per_start=goals_per_start, mix=_mix(mix), bins_m=_bins(bins_m), min_geodesic_m=min_geodesic_m,
                     max_geodesic_m=max_geodesic_m, detour_promote_ratio=detour_promote_ratio,
                     agnostic_per_start=agnostic_per_start, strict_quotas=strict_quotas, seed=seed)
    with console.status("sampling goals"):
        rep = sample_goals(store, cfg, scenes=scene, preview_dir=preview_dir)
    for w in rep.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}", highlight=False, soft_wrap=True)
    t = Table("scene", "starts used", "skipped", "goals", *[b[0] for b in cfg.bins_m], "agnostic", "seconds")
    for sid, sg in rep.scenes.items():
        counts = {}
        for r in sg.rows:
            counts[r["difficulty"]] = counts.get(r["difficulty"], 0) + 1
        used = len({r["start_id"] for r in sg.rows})
        t.add_row(sid, str(used), str(sg.skipped_starts), str(len(sg.rows)), *[str(counts.get(b[0], 0)) for b in cfg.bins_m],
                  str(counts.get("agnostic", 0)), f"{sg.stats['seconds']:.1f}")
    out.print(t)
    for p in rep.previews:
        out.print(f"wrote {p}")


def _print_store(store_path: Path) -> None:
    from sidp_data.cli_store import print_store_info

    print_store_info(store_path)


@app.command()
@cli_errors
def preview(
    store: Path = typer.Argument(..., help="Store folder."),
    out_dir: Path = typer.Option(Path("previews"), help="Folder for the PNG files."),
    scene: Optional[list[str]] = typer.Option(None, help="Scene id (repeatable); default all."),
):
    """Pictures of what a store holds: per scene, a start's RGB memory and depth."""
    from sidp_data.preview import write_previews
    from sidp_data.store import Store

    for p in write_previews(Store.open(store), out_dir, scene):
        out.print(f"wrote {p}")


@app.command()
@cli_errors
def demo(
    out_dir: Path = typer.Argument(Path("demo_out"), help="Working folder for the sample data, the store and pictures."),
    seed: int = typer.Option(0, help="Seed of the sample data."),
):
    """The data half of the README's main job: synthesise, import, build ESDF and nav maps, sample goals, write pictures."""
    from sidp_data.goals import GoalConfig, sample_goals
    from sidp_data.ingest import ImportConfig, import_episodes
    from sidp_data.maps import MapsConfig, build_esdf
    from sidp_data.preview import write_previews
    from sidp_data.store import Store
    from sidp_data.synth import SynthConfig, synthesize

    sample, store, pics = out_dir / "sample", out_dir / "store", out_dir / "previews"
    with console.status("synthesising sample data"):
        synthesize(sample, SynthConfig(scenes=2, episodes_per_scene=3, seed=seed))
    rep = import_episodes(sample, store, ImportConfig(start_every=8), overwrite=True)
    out.print(f"imported {rep.frames} frames at {rep.frames_per_s:.0f} frames/s")
    with console.status("building ESDF and navigation maps"):
        maps = build_esdf(store, MapsConfig(voxel_size_m=0.05), preview=pics / "esdf.png")
    for sid, st in maps.stats.items():
        out.print(f"ESDF {sid}: {st.get('n_voxels', 0):,} voxels in {st['seconds']:.1f} s, {st['traversable_cells']} traversable cells")
    with console.status("sampling goals"):
        goals = sample_goals(store, GoalConfig(goals_per_start=8, agnostic_per_start=2, seed=seed), preview_dir=pics)
    for w in goals.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}", highlight=False, soft_wrap=True)
    _print_store(store)
    for p in [*write_previews(Store.open(store), pics), *maps.previews, *goals.previews]:
        out.print(f"wrote {p}")


# Commands defined in their own modules register on `app` / `store_app` when imported.
import sidp_data.cli_pipeline  # noqa: E402,F401
import sidp_data.cli_store  # noqa: E402,F401


def main() -> None:
    app()


if __name__ == "__main__":
    # Plug-in commands register on the importable module, not on __main__: run that one.
    from sidp_data.cli import main as _main

    sys.exit(_main())
