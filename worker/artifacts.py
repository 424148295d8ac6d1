"""Writing artifacts atomically (temporary name, fsync, rename): the helpers live in qcore.atomic."""

from qcore.atomic import write_bytes_atomic, write_json_atomic, write_npy_atomic

__all__ = ["write_bytes_atomic", "write_json_atomic", "write_npy_atomic"]
