# Grid glove spec: a 32 x 32 sensor matrix with 548 active cells (a STAG-style knitted glove: one
# palm block and five finger strips), read by `biview-touch layout --grid` (format:
# biview_touch_ros/core/layout_builder.py, GridSpec). Built into grid_32x32_548.yaml (+ .png) with
#   biview-touch layout --grid config/layouts/grid_32x32.spec.yaml --out config/layouts/grid_32x32_548.yaml
#
# The picture is the RIGHT glove seen looking at the palm, fingertips at row 0 (top), so the thumb
# is on the right; the builder mirrors it into the canonical frame (thumb toward -x).
# '.' = no sensor; every other character is a region symbol (regions: below).
name: grid_32x32_548
rows: 32
cols: 32
pitch_m: 0.005
hand: right
view: palm
fingers_toward: top
order: row_major      # taxel i = the i-th active cell, row by row (the driver's readout order)
picture:
- "...............MMMM............."
- "..........RRRR.MMMM............."
- "..........RRRR.MMMM.IIII........"
- "..........RRRR.MMMM.IIII........"
- "......LLL.RRRR.MMMM.IIII........"
- "......LLL.RRRR.MMMM.IIII........"
- "......LLL.RRRR.MMMM.IIII........"
- "......LLL.RRRR.MMMM.IIII........"
- "......LLL.RRRR.MMMM.IIII........"
- "......LLL.RRRR.MMMM.IIII........"
- "......LLL.RRRR.MMMM.IIII....TTT."
- "......LLL.RRRR.MMMM.IIII....TTT."
- "......LLL.RRRR.MMMM.IIII....TTT."
- "......LLL.RRRR.MMMM.IIII....TTT."
- "......LLL.RRRR.MMMM.IIII....TTT."
- "......LLL.RRRR.MMMM.IIII....TTT."
- "......uuuuuuccccccrrrrrr...TTT.."
- "......uuuuuuccccccrrrrrr...TTT.."
- "......uuuuuuccccccrrrrrr...TTT.."
- "......uuuuuuccccccrrrrrr...TTT.."
- "......uuuuuuccccccrrrrrr.TTT...."
- "......uuuuuuccccccrrrrrr.TTT...."
- "......uuuuuuccccccrrrrrr.TTT...."
- "......uuuuuuccccccrrrrrr.TTT...."
- "......hhhhhhpppppptttttt.TTT...."
- "......hhhhhhpppppptttttt.TTT...."
- "......hhhhhhpppppptttttt........"
- "......hhhhhhpppppptttttt........"
- "......hhhhhhpppppptttttt........"
- "......hhhhhhpppppptttttt........"
- "......hhhhhhpppppptttttt........"
- "........hhhhpppppptttt.........."
regions:
  thumb: {kind: finger, symbol: T}
  index: {kind: finger, symbol: I}
  middle: {kind: finger, symbol: M}
  ring: {kind: finger, symbol: R}
  little: {kind: finger, symbol: L}
  distal_radial: {kind: palm, symbol: r}
  distal_central: {kind: palm, symbol: c}
  distal_ulnar: {kind: palm, symbol: u}
  proximal_thenar: {kind: palm, symbol: t}
  proximal_central: {kind: palm, symbol: p}
  proximal_hypothenar: {kind: palm, symbol: h}
