"""Real-image ground truth from a ChArUco board: board poses per photo, part-on-board poses, a BOP scene.

``kspecpose board`` prints the board; ``kspecpose label`` finds it in every photo
(OpenCV aruco), composes each part's object-to-board pose with the board-to-camera
pose of each photo, renders the masks and writes a BOP dataset that
:class:`~kspecpose.data.bop.BopDataset` and ``kspecpose evaluate`` read unchanged.

Convention:
    Board frame: OpenCV's ChArUco frame, origin at the grid's top-left outer corner as
    printed, x right, y down the board, z into the board, mm. Part poses on the board
    are object-to-board; photo poses are board-to-camera; BOP poses object-to-camera.
"""

from kspecpose.label.board import BOARD_FILE, BoardError, BoardSpec, board_image, load_board, write_board
from kspecpose.label.board_pose import BoardPose, board_detector, check_intrinsics_for_image, estimate_board_pose, intrinsics_matrix
from kspecpose.label.masks import InstanceMaskRenderer, InstanceMasks
from kspecpose.label.part_poses import (
    PartOnBoard,
    PartPoseError,
    align_parts,
    load_part_poses,
    part_aliases,
    part_names_in_file,
    part_on_board,
    parts_in_camera,
    read_part_pose_entries,
    save_part_poses,
)
from kspecpose.label.photos import LabelError, Photo, detect_boards, list_images, load_photos
from kspecpose.label.writer import LabelResult, write_label_scene

__all__ = [
    "BOARD_FILE",
    "BoardError",
    "BoardPose",
    "BoardSpec",
    "InstanceMaskRenderer",
    "InstanceMasks",
    "LabelError",
    "LabelResult",
    "PartOnBoard",
    "PartPoseError",
    "Photo",
    "align_parts",
    "board_detector",
    "board_image",
    "check_intrinsics_for_image",
    "detect_boards",
    "estimate_board_pose",
    "intrinsics_matrix",
    "list_images",
    "load_board",
    "load_part_poses",
    "load_photos",
    "part_aliases",
    "part_names_in_file",
    "part_on_board",
    "parts_in_camera",
    "read_part_pose_entries",
    "save_part_poses",
    "write_board",
    "write_label_scene",
]
