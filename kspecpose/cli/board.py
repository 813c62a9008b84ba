"""``kspecpose board key=value ...``: write a printable ChArUco board and its ``board.yaml`` (``conf/board.yaml``)."""

from __future__ import annotations

import sys

from omegaconf import DictConfig, OmegaConf


def run(cfg: DictConfig):
    """Write the board as configured; returns the ``board.yaml`` path."""
    from kspecpose.label import BoardSpec, write_board

    spec = BoardSpec(
        squares_x=cfg.squares_x,
        squares_y=cfg.squares_y,
        square_mm=cfg.square_mm,
        marker_mm=cfg.marker_mm,
        dictionary=str(cfg.dictionary),
        legacy_pattern=bool(cfg.legacy_pattern),
    )
    return write_board(spec, cfg.output_dir, dpi=float(cfg.dpi), margin_mm=float(cfg.margin_mm))


def main(argv: list[str] | None = None) -> int:
    from hydra.errors import HydraException

    from kspecpose.training import compose_config

    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print("usage: kspecpose board [key=value ...]   (defaults in conf/board.yaml)\n")
        print(OmegaConf.to_yaml(compose_config([], config_name="board")))
        return 0
    try:
        path = run(compose_config(argv, config_name="board"))
    except (ValueError, OSError, HydraException) as exc:
        print(f"kspecpose board: error: {exc}", file=sys.stderr)
        return 2
    d = path.parent
    print(f"wrote {d / 'board.png'}, {d / 'board.pdf'} (print at 100 %) and {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
