"""``sidp-train``: commands over a scene store (read-only)."""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import typer
from rich.console import Console

from sidp_data.cli import cli_errors

app = typer.Typer(no_args_is_help=True, add_completion=False, help="SIDP training, evaluation and inference over a scene store.")
out = Console(width=None if Console().is_terminal else 140)


@app.callback()
def _root() -> None:
    """SIDP training, evaluation and inference over a scene store."""
warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")


@app.command()
@cli_errors
def inspect(
    store: Path = typer.Argument(..., help="Store folder."),
    batch_size: int = typer.Option(8, help="Batch size for the loader throughput figure."),
    batches: int = typer.Option(4, help="How many batches to time."),
):
    """Load training samples as the policy sees them (letterboxed 224x224, depth clipped to 0.1-5 m) and print shapes and loader speed."""
    import torch

    from sidp_data.store import Store
    from sidp_train.data import StartDataset

    ds = StartDataset(Store.open(store))
    if len(ds) == 0:
        raise typer.BadParameter("store holds no starts")
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    n = 0
    for b, batch in enumerate(loader):
        if b == 0:
            for k, v in batch.items():
                if isinstance(v, torch.Tensor):
                    out.print(f"{k:12s} {tuple(v.shape)} {v.dtype}")
        n += len(batch["start_id"])
        if b + 1 >= batches:
            break
    dt = time.perf_counter() - t0
    out.print(f"{len(ds)} starts in {len(ds.store.scenes)} scenes; loaded {n} samples in {dt:.2f} s ({n / dt:.1f} samples/s)")


def main() -> None:
    app()
if __name__ == "__main__":
    main()
