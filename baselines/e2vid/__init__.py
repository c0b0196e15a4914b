"""E2VID+ (recurrent event-to-video network) + stitching baselines: ``e2vid-stitch`` and ``e2vid-gtpose``.

Importing this package imports neither torch nor cv2 (they load when a method is set up).
"""

from baselines.e2vid.plugin import E2VIDGTPose, E2VIDStitch

__all__ = ["E2VIDStitch", "E2VIDGTPose"]
