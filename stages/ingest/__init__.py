"""The ingest stage: discover sequences, read ETH3D-layout or TUM RGB-D folders, download ETH3D.

The pipeline calls :func:`discover_sequences`, then :func:`ingest_sequence` per sequence (recording
:func:`failed_sequence_row` when it raises :class:`stages.common.InputError`), and
:func:`download_eth3d` when ETH3D data is not on disk yet.
"""

from .discover import discover_sequences, looks_like_sequence, read_split_lists
from .download import DownloadConfig, DownloadError, DownloadResult, download_eth3d
from .reader import failed_sequence_row, ingest_sequence
from .types import DATASET_KINDS, IngestConfig, IngestedSequence, SequenceRef

__all__ = [
    "DATASET_KINDS",
    "DownloadConfig",
    "DownloadError",
    "DownloadResult",
    "IngestConfig",
    "IngestedSequence",
    "SequenceRef",
    "discover_sequences",
    "download_eth3d",
    "failed_sequence_row",
    "ingest_sequence",
    "looks_like_sequence",
    "read_split_lists",
]
