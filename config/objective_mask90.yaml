# Objective of the masking experiment (issue "pretraining that converges", item 5): the shipped
# objective with p_distractor raised from 0.25 to 0.9, so that most of the target hand's regions
# outside the primary group are hidden and completion has to lean on the other hand.
# models/report/mask_incentive.md measures the incentive: the other hand's ridge R^2 gain on the
# coupled tasks' primary group is +0.042 at p = 0.25 and +0.176 at p = 0.9 (uncoupled: +0.002 / +0.006).
extends: objective.yaml
p_distractor: 0.9
