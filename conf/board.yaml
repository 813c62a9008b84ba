# `kspecpose board [overrides]`: write a printable ChArUco board (board.png, board.pdf at true size) and
# board.yaml (its settings, read back by `kspecpose label board=DIR/board.yaml`).
# Example: kspecpose board squares_x=7 squares_y=5 square_mm=30 marker_mm=22 dictionary=DICT_5X5_100 output_dir=board
squares_x: 7
squares_y: 5
square_mm: 30.0
marker_mm: 22.0
dictionary: DICT_5X5_100   # any OpenCV predefined ArUco dictionary (DICT_4X4_50 ... DICT_7X7_1000, DICT_ARUCO_ORIGINAL)
legacy_pattern: false      # true only for boards printed by OpenCV < 4.6 with an even number of rows
dpi: 300                   # board.png resolution; board.pdf prints at true size whatever the dpi
margin_mm: 10.0            # white margin around the grid
output_dir: board
