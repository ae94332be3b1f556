# BiView-Touch self-supervised objective (seed §Method, "Functional Masking and EMA Targets" and
# "Counterfactual Correspondence Objective"; values from the seed's training protocol).
#
#   L = L_comp + lambda_sync * L_sync + lambda_layout * L_layout
#   L_sync   = mean_b [mu_sync   + E+_b - E^Delta_b]_+      (synchronized beats time-shifted source)
#   L_layout = mean_b [mu_layout + E+_b - E^pi_b]_+         (synchronized beats region-permuted source)
# Loaded by biview_touch_ros.model.losses.ObjectiveConfig.load(); unknown or missing keys are errors.
mu_sync: 0.1            # temporal ranking margin (in units of E = 2 - 2 cos, range [0, 4])
mu_layout: 0.05         # layout ranking margin
lambda_sync: 1.0        # weight of L_sync
lambda_layout: 0.5      # weight of L_layout (auxiliary regularizer, smaller weight)
use_sync: true          # false = "w/o L_sync" ablation (the Delta branch is not needed)
use_layout: true        # false = "w/o L_layout" ablation (the pi branch is not needed)
p_distractor: 0.25      # each region outside the primary group is also masked (whole window) with this probability
momentum_start: 0.996   # EMA teacher momentum at step 0 (cosine schedule)
momentum_end: 1.0       # EMA teacher momentum at the last optimizer step
projection_seed: 0      # seed of the frozen target projection head A (LayerNorm + Linear)
# warn when collapse_stats(Z)["batch_std_ratio"] of Z_T or Z_hat falls below this: ~1 for independent
# unit vectors, 0 for input-independent latents; a freshly initialised tiny model measured 0.15 (noise
# windows) to 0.25 (windows with distinct regional loads), so 0.02 flags real collapse only
collapse_std_ratio: 0.02
