# Hand layout 'pads_20': 20 taxels, 11 regions.
# Built by `biview-touch layout --csv config/layouts/pads_20.csv --hand right` (taxel i = the CSV row with index i).
# Coordinates: canonical mirrored metres (palm up, fingers +y, thumb toward -x for both hands).
# centroid: mean of the region's taxel coordinates. functional_groups: the default rule of
# biview_touch_ros/core/layout_builder.py (fingers, adjacent finger pairs, palm regions, proximal-distal
# palm pairs, finger-palm pairs).
name: pads_20
num_taxels: 20
regions:
- {name: thumb, kind: finger, taxels: 0-1, centroid: [-0.0485, 0.041]}
- {name: index, kind: finger, taxels: 2-4, centroid: [-0.0135, 0.119]}
- {name: middle, kind: finger, taxels: 5-7, centroid: [0.0105, 0.127]}
- {name: ring, kind: finger, taxels: 8-10, centroid: [0.0325, 0.119]}
- {name: little, kind: finger, taxels: 11-13, centroid: [0.0545, 0.099]}
- {name: distal_radial, kind: palm, taxels: 14, centroid: [-0.0105, 0.054]}
- {name: distal_central, kind: palm, taxels: 15, centroid: [0.0155, 0.056]}
- {name: distal_ulnar, kind: palm, taxels: 16, centroid: [0.0425, 0.053]}
- {name: proximal_thenar, kind: palm, taxels: 17, centroid: [-0.0155, 0.004]}
- {name: proximal_central, kind: palm, taxels: 18, centroid: [0.0145, 0.0]}
- {name: proximal_hypothenar, kind: palm, taxels: 19, centroid: [0.0445, 0.004]}
coordinates:
- [-0.0575, 0.056]
- [-0.0395, 0.026]
- [-0.0155, 0.144]
- [-0.0135, 0.119]
- [-0.0115, 0.094]
- [0.0095, 0.154]
- [0.0105, 0.127]
- [0.0115, 0.1]
- [0.0335, 0.145]
- [0.0325, 0.119]
- [0.0315, 0.093]
- [0.0575, 0.12]
- [0.0545, 0.099]
- [0.0515, 0.078]
- [-0.0105, 0.054]
- [0.0155, 0.056]
- [0.0425, 0.053]
- [-0.0155, 0.004]
- [0.0145, 0.0]
- [0.0445, 0.004]
functional_groups:
  thumb: [thumb]
  index: [index]
  middle: [middle]
  ring: [ring]
  little: [little]
  thumb+index: [thumb, index]
  index+middle: [index, middle]
  middle+ring: [middle, ring]
  ring+little: [ring, little]
  distal_radial: [distal_radial]
  distal_central: [distal_central]
  distal_ulnar: [distal_ulnar]
  proximal_thenar: [proximal_thenar]
  proximal_central: [proximal_central]
  proximal_hypothenar: [proximal_hypothenar]
  distal_radial+proximal_thenar: [distal_radial, proximal_thenar]
  distal_central+proximal_central: [distal_central, proximal_central]
  distal_ulnar+proximal_hypothenar: [distal_ulnar, proximal_hypothenar]
  thumb+proximal_thenar: [thumb, proximal_thenar]
  index+distal_radial: [index, distal_radial]
  middle+distal_central: [middle, distal_central]
  ring+distal_ulnar: [ring, distal_ulnar]
  little+proximal_hypothenar: [little, proximal_hypothenar]
