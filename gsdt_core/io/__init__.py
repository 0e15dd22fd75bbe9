"""Input and output: MOTChallenge text files, ``seqinfo.ini`` and frame sources (video, images, MOT sequences)."""

from gsdt_core.io.mot import (
    GroundTruthLayout,
    MotGroundTruth,
    MotResultWriter,
    MotTracks,
    format_mot_row,
    read_mot_ground_truth,
    read_mot_results,
    read_mot_rows,
    write_mot_results,
)
from gsdt_core.io.seqinfo import SequenceInfo, read_seqinfo, write_seqinfo
from gsdt_core.io.sources import (
    FrameSource,
    ImageFolderSource,
    MotSequenceSource,
    VideoFileSource,
    open_source,
)

__all__ = [
    "FrameSource",
    "GroundTruthLayout",
    "ImageFolderSource",
    "MotGroundTruth",
    "MotResultWriter",
    "MotSequenceSource",
    "MotTracks",
    "SequenceInfo",
    "VideoFileSource",
    "format_mot_row",
    "open_source",
    "read_mot_ground_truth",
    "read_mot_results",
    "read_mot_rows",
    "read_seqinfo",
    "write_mot_results",
    "write_seqinfo",
]
