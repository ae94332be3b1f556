# `biview-touch bench` defaults (inference latency / throughput benchmark).
configs: [paper, small]     # model configs (config/model_<name>.yaml) to measure
dtypes: [float32, bfloat16]
batch_sizes: [1, 8]         # batch 1 = online latency; >1 = offline throughput
warmup_iters: 3
min_iters: 5
max_seconds: 4.0            # per cell: stop after this much measured time once min_iters ran
roofline_matmul_n: 1024     # square matmul size for the measured fp32 / bf16 roofline
roofline_seconds: 1.0

# `biview-touch bench --train CACHE`: pretraining throughput per execution path (train/trainbench.py).
# Each candidate runs in a fresh process on the same cache, seed and batches; rounds are interleaved.
# The first candidate is the baseline of the ratios and of the loss agreement.
train:
  config: small             # train settings (config/train_<name>.yaml) the candidates run
  batch_size: 16
  warmup_steps: 3           # untimed steps (allocator warm-up, torch.compile compilation)
  steps: 8                  # timed steps
  rounds: 2                 # interleaved repetitions (median reported)
  timeout_s: 900            # per candidate process
  candidates:
    - {name: eager fp32, dtype: float32, threads: 1, ranks: 1, compile: false}
    - {name: eager fp32 2 threads, dtype: float32, threads: 2, ranks: 1, compile: false}
    - {name: compile fp32, dtype: float32, threads: 1, ranks: 1, compile: true}
    - {name: bf16 copies, dtype: bfloat16, threads: 1, ranks: 1, compile: false}
    - {name: bf16 copies 2 threads, dtype: bfloat16, threads: 2, ranks: 1, compile: false}
    - {name: compile bf16, dtype: bfloat16, threads: 1, ranks: 1, compile: true}
    - {name: fp32 2 ranks (gloo DDP), dtype: float32, threads: 1, ranks: 2, compile: false}
    - {name: bf16 copies 2 ranks (gloo DDP), dtype: bfloat16, threads: 1, ranks: 2, compile: false}
    - {name: compile bf16 2 ranks (gloo DDP), dtype: bfloat16, threads: 1, ranks: 2, compile: true}
