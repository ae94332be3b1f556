# Calibration of a raw glove (input_type uint8_multiarray | uint16_multiarray | int16_multiarray):
# how its ADC counts, published in wiring order, become the model's input units in the hand
# layout's canonical order. Read by biview_touch_ros/stream/glove_input.py (GloveCalibration; every key,
# its unit and bounds are declared there). Use it with the node's `calibration_path` parameter or
# `biview-touch replay|windows --calibration FILE`.
#
# This example: a 290-taxel piezoresistive glove read by a 12-bit ADC at 3.3 V, every taxel fitted
# with the published power law U = 0.7216 * F^0.5025 + 0.0398 (U in volts, F in newtons, against
# an F/T sensor), wired in canonical order (identity index map), no saturation below full scale and
# no broken taxel.
name: example_piezoresistive_glove_12bit
wiring_width: 290             # W: raw values per message (the driver's wiring order)
num_taxels: 290               # C: canonical taxels (= the hand layout's num_taxels)
index_map: null               # canonical taxel i <- raw[index_map[i]] (C wiring indices); null = identity
                              # (or the hand layout file's own `index_map` key)
adc:                          # counts -> volts: U = offset + scale * count
  scale: 0.000805860805860806 # V per count: 3.3 V / 4095
  offset: 0.0                 # V at count 0
  min_count: 0                # a frame with a count outside min_count..max_count cannot come from this
  max_count: 4095             # 12 bits; ADC: it is dropped as out_of_range (never clamped and served)
# The readings must be finite float32 over the whole ADC range (checked at load at both ends: the
# conversion is monotone): e.g. power_law.b: 0.01 overflows from count 2224 and is refused.
power_law:                    # U = a * F^b + c, inverted per taxel: F = ((U - c) / a)^(1 / b); U <= c reads 0
  a: 0.7216                   # V per N^b (one number: every taxel; or a list of 290, canonical order)
  b: 0.5025
  c: 0.0398                   # V at zero load
# linear: {offset: 0.0398, gain: 1.0}   # instead of power_law: reading = (U - offset) * gain
saturation: null              # count at/above which a taxel is saturated (clamped, counted); null = max_count
dead: []                      # canonical indices of broken taxels: they read 0
