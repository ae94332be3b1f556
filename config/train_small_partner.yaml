# The long pretraining run of issue 9 on the fastest measured path: config/train_small.yaml (20 epochs,
# dtype auto: bf16 compute copies where the CPU has native bf16, else fp32) with the Delta source taken from a batch partner (train/batches.py: same-session
# pairs, the student encodes 2B windows per step instead of 3B). Run it on two gloo ranks with --compile:
#   torchrun --standalone --nproc-per-node 2 "$(which biview-touch)" pretrain CACHE --out RUN \
#       --config config/train_small_partner.yaml --compile --threads 1 --budget-minutes M   (then --resume)
# An overlay: keys here are deep-merged over train_small.yaml.
extends: train_small.yaml
delta_source: batch_partner
