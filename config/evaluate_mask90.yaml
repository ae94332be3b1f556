# Evaluation of the masking experiment (config/train_small_mask90.yaml, p_distractor 0.9): the shipped
# small-model protocol (config/evaluate_small.yaml) with the p = 0.9 cross-hand backbone as the headline
# method and the p = 0.9 within-hand backbone as its reference, so cross_beats_within_on_coupled compares
# two backbones trained with the same masking. The L_sync pair stays the shipped one (biview / no_sync,
# both p = 0.25): no p = 0.9 run without L_sync was trained.
extends: evaluate_small.yaml
main_method: m90_cross
reference_methods: [m90_within/per_hand, m90_within/bilateral]
interventions:
  methods: [m90_cross]
dependence:
  methods: [m90_cross]
