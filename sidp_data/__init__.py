"""sidp-data: InternData-N1 episodes and scene meshes into a Zarr + Parquet scene store."""

__version__ = "0.1.0"

from sidp_data.errors import InputDataError, SidpError, StoreError  # noqa: E402


def open_store(path, mode: str = "r"):
    """Open a scene store (see ``sidp_data.store.Store``)."""
    from sidp_data.store import Store

    return Store.open(path, mode=mode)


__all__ = ["open_store", "SidpError", "StoreError", "InputDataError", "__version__"]
