"""Input/output at the boundary of the library: video files (and, later, CSV)."""
from .video import VideoChunk, VideoError, VideoInfo, VideoReader, probe_video, write_video

__all__ = ["VideoChunk", "VideoError", "VideoInfo", "VideoReader", "probe_video", "write_video"]
