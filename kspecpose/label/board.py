"""The ChArUco board: its settings (``board.yaml``), the OpenCV board object and a printable image.

Convention:
    The board frame is OpenCV's ChArUco board frame: origin at the top-left outer
    corner of the square grid as printed (not of the paper margin), x to the right,
    y down the board, z into the board (so parts lying on the board have z <= 0);
    millimetres. The top-left square is black.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from kspecpose.atomic import atomic_write

BOARD_FILE = "board.yaml"
MM_PER_INCH = 25.4


class BoardError(ValueError):
    """A board setting or ``board.yaml`` that cannot describe a ChArUco board; the message names it."""


def import_cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ImportError("kspecpose.label needs OpenCV: pip install opencv-python-headless") from exc
    return cv2


@dataclass(frozen=True)
class BoardSpec:
    """What is printed: a ``squares_x`` x ``squares_y`` chessboard with ArUco markers in the white squares.

    Args:
        squares_x, squares_y: squares along x (width) and y (height); each >= 2.
        square_mm: side of one square as printed, mm.
        marker_mm: side of one marker, mm (< ``square_mm``).
        dictionary: OpenCV predefined ArUco dictionary name, e.g. ``'DICT_5X5_100'``.
        legacy_pattern: boards made before OpenCV 4.6 with an even number of rows start with a white square.

    Example:
        >>> spec = BoardSpec(7, 5, 30.0, 22.0, "DICT_5X5_100")
        >>> spec.size_mm, spec.num_corners
        ((210.0, 150.0), 24)
    """

    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 30.0
    marker_mm: float = 22.0
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False

    def __post_init__(self) -> None:
        for name in ("squares_x", "squares_y"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 2:
                raise BoardError(f"{name}: expected an integer >= 2, got {v!r}")
        for name in ("square_mm", "marker_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise BoardError(f"{name}: expected a length > 0 in mm, got {v!r}")
        if not self.marker_mm < self.square_mm:
            raise BoardError(f"marker_mm: must be smaller than square_mm ({self.square_mm}), got {self.marker_mm}")
        cv2 = import_cv2()
        code = getattr(cv2.aruco, str(self.dictionary), None)
        if not str(self.dictionary).startswith("DICT_") or not isinstance(code, int):
            known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)
            raise BoardError(f"dictionary: unknown ArUco dictionary {self.dictionary!r}; expected one of {', '.join(known)}")
        n_markers = self.squares_x * self.squares_y // 2
        size = cv2.aruco.getPredefinedDictionary(code).bytesList.shape[0]
        if n_markers > size:
            raise BoardError(f"dictionary: {self.dictionary} has {size} markers, a {self.squares_x}x{self.squares_y} board needs {n_markers}")

    @property
    def size_mm(self) -> tuple[float, float]:
        """Printed grid size ``(width, height)`` in mm."""
        return float(self.squares_x * self.square_mm), float(self.squares_y * self.square_mm)

    @property
    def num_corners(self) -> int:
        """Inner chessboard corners (the points the pose is solved from)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def cv_board(self) -> Any:
        """The ``cv2.aruco.CharucoBoard`` (OpenCV >= 4.7 API), lengths in mm."""
        cv2 = import_cv2()
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((int(self.squares_x), int(self.squares_y)), float(self.square_mm), float(self.marker_mm), d)
        board.setLegacyPattern(bool(self.legacy_pattern))
        return board

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def describe(self) -> str:
        return f"{self.squares_x}x{self.squares_y} squares of {self.square_mm:g} mm, markers {self.marker_mm:g} mm, {self.dictionary}"


def board_image(spec: BoardSpec, px_per_mm: float, margin_mm: float = 0.0) -> np.ndarray:
    """The board as OpenCV draws it: ``(H, W)`` uint8, ``px_per_mm`` pixels per mm, white margin around the grid.

    Convention:
        Without margin, pixel ``(u, v)`` (centre at integers) shows board point
        ``((u + 0.5) / px_per_mm, (v + 0.5) / px_per_mm, 0)`` mm when the grid size is a whole number of pixels.

    Example:
        >>> board_image(BoardSpec(4, 3, 10.0, 7.0, "DICT_4X4_50"), px_per_mm=2.0, margin_mm=5.0).shape
        (80, 100)
    """
    w_mm, h_mm = spec.size_mm
    margin = int(round(margin_mm * px_per_mm))
    size = (int(round(w_mm * px_per_mm)) + 2 * margin, int(round(h_mm * px_per_mm)) + 2 * margin)
    return spec.cv_board().generateImage(size, marginSize=margin, borderBits=1)


def write_board(spec: BoardSpec, output_dir: str | Path, dpi: float = 300.0, margin_mm: float = 10.0) -> Path:
    """Write ``board.png``, ``board.pdf`` (true size when printed at 100 %) and ``board.yaml``; returns the yaml path.

    Each file is written atomically. ``board.yaml`` holds the :class:`BoardSpec` fields
    (read back by :func:`load_board`) and the print settings.
    """
    import yaml
    from PIL import Image

    if not (np.isfinite(dpi) and dpi > 0):
        raise BoardError(f"dpi: expected a number > 0, got {dpi!r}")
    if not (np.isfinite(margin_mm) and margin_mm >= 0):
        raise BoardError(f"margin_mm: expected a length >= 0 in mm, got {margin_mm!r}")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    img = Image.fromarray(board_image(spec, px_per_mm=dpi / MM_PER_INCH, margin_mm=margin_mm))
    atomic_write(out / "board.png", lambda p: img.save(p, format="PNG", dpi=(dpi, dpi)))
    # PIL sizes the PDF page from the resolution: pixels / dpi inches = the board's true size.
    atomic_write(out / "board.pdf", lambda p: img.save(p, format="PDF", resolution=float(dpi)))
    content = {**spec.to_dict(), "print": {"dpi": float(dpi), "margin_mm": float(margin_mm)}}
    header = f"# ChArUco board for `kspecpose label board=...`: {spec.describe()}.\n# Print board.pdf at 100 % (no fit-to-page) and measure a square: it must be {spec.square_mm:g} mm.\n"
    atomic_write(out / BOARD_FILE, lambda p: p.write_text(header + yaml.safe_dump(content, sort_keys=False), encoding="utf-8"))
    return out / BOARD_FILE


def load_board(path: str | Path) -> BoardSpec:
    """Read a ``board.yaml`` written by :func:`write_board` (unknown keys other than ``print`` raise).

    Raises:
        BoardError: missing or unreadable file, or a bad setting; the message names the file.
    """
    import yaml

    p = Path(path)
    if p.is_dir():
        p = p / BOARD_FILE
    if not p.is_file():
        raise BoardError(f"{p}: board file not found (write one with `kspecpose board output_dir=...`)")
    try:
        content = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise BoardError(f"{p}: not a readable YAML file ({exc})") from exc
    if not isinstance(content, dict):
        raise BoardError(f"{p}: expected a mapping of board settings, got {type(content).__name__}")
    names = {f.name for f in fields(BoardSpec)}
    unknown = sorted(set(content) - names - {"print"})
    if unknown:
        raise BoardError(f"{p}: unknown keys {unknown}; expected {sorted(names)}")
    try:
        return BoardSpec(**{k: v for k, v in content.items() if k in names})
    except BoardError as exc:
        raise BoardError(f"{p}: {exc}") from None
