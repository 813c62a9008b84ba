"""Pictures people look at: pose overlays."""

from kspecpose.viz.overlay import draw_pose_overlay

__all__ = ["draw_pose_overlay"]
