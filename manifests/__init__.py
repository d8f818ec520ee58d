"""Manifest contracts: explicit pyarrow schemas and atomic, validated Parquet IO.

This package imports nothing else of syncpose.
"""

from .io import (
    ManifestError,
    atomic_open,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    read_manifest,
    read_metadata,
    to_table,
    write_manifest,
)
from .matrices import column_to_matrices, matrices_to_column
from .schemas import DISTORTION_FIELDS, POSE_KINDS, SCHEMA_VERSION, SCHEMAS, register_schema, schema_for

__all__ = [
    "DISTORTION_FIELDS",
    "POSE_KINDS",
    "SCHEMA_VERSION",
    "SCHEMAS",
    "ManifestError",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "column_to_matrices",
    "matrices_to_column",
    "read_manifest",
    "read_metadata",
    "register_schema",
    "schema_for",
    "to_table",
    "write_manifest",
]
