"""sidp-data: InternData-N1 episodes and scene meshes into a Zarr + Parquet scene store."""

__version__ = "0.1.0"

from sidp_data.errors import InputDataError, SidpError, StoreError  # noqa: E402


def open_store(path, mode: str = "r", *, storage_options: dict | None = None, verify_reads: bool | None = None):
    """Open a scene store: a folder or an fsspec URL (s3://, gs://, http(s)://, file://); see ``Store.open``."""
    from sidp_data.store import Store

    return Store.open(path, mode=mode, storage_options=storage_options, verify_reads=verify_reads)


__all__ = ["open_store", "SidpError", "StoreError", "InputDataError", "__version__"]
