# `biview-touch bench` defaults (inference latency / throughput of every runtime, biview_touch_ros/serving/bench.py).
configs: [paper, small]     # model configs (config/model_<name>.yaml) to measure
cells:                      # runtime x dtype (biview_touch_ros/serving/runtimes.py), each for every config, thread count, batch
  - {runtime: torch, dtype: float32}          # eager fp32: the baseline of the ratios
  - {runtime: torch, dtype: bfloat16}         # eager bf16 autocast
  - {runtime: torch-compile, dtype: bfloat16} # inductor (compiled at build: minutes for the paper config)
  - {runtime: openvino, dtype: float32}
  - {runtime: openvino, dtype: bfloat16}      # INFERENCE_PRECISION_HINT bf16 (AMX / AVX512-BF16 CPUs)
threads: [1, 2]             # the first is the ratios' baseline (eager fp32 at 1 thread)
batch_sizes: [1, 8]         # batch 1 = online latency; >1 = offline throughput
rounds: 3                   # interleaved timing rounds over all cells (the machine is shared and noisy)
warmup_iters: 3             # untimed calls per cell and batch after the build
min_iters: 6                # timed calls per cell and batch, at least (split over the rounds)
max_seconds: 4.0            # per cell and batch: measured time (split over the rounds) once min_iters ran
roofline_matmul_n: 1024     # square matmul size for the measured fp32 / bf16 roofline
roofline_seconds: 1.0

# `biview-touch bench --train CACHE`: pretraining throughput per execution path (train/trainbench.py).
# Each candidate runs in a fresh process on the same cache, seed and batches; rounds are interleaved.
# The first candidate is the baseline of the ratios. delta_source (default independent) picks the Delta
# sampler (train settings' delta_source); each loss is compared with the first eager fp32 1-rank candidate of
# the same delta_source (batch_partner draws other Delta sources, so other losses). compiled_attention (default
# elementwise) picks the path of compiled fp32 attention over short keys (model/attention.py): elementwise =
# inductor-fused products and sums, sdpa = the ATen flash kernel (the compiled path before it).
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
    - {name: eager fp32 batch-partner, dtype: float32, threads: 1, ranks: 1, compile: false, delta_source: batch_partner}
    - {name: bf16 copies batch-partner, dtype: bfloat16, threads: 1, ranks: 1, compile: false,
       delta_source: batch_partner}
    - {name: compile bf16 batch-partner, dtype: bfloat16, threads: 1, ranks: 1, compile: true,
       delta_source: batch_partner}
    - {name: compile bf16 2 ranks batch-partner (gloo DDP), dtype: bfloat16, threads: 1, ranks: 2, compile: true,
       delta_source: batch_partner}
    # the same path in fp32: the fastest where the CPU has no native bf16 (AVX2-only CPUs emulate it, ~5x slower)
    - {name: compile fp32 2 ranks batch-partner (gloo DDP), dtype: float32, threads: 1, ranks: 2, compile: true,
       delta_source: batch_partner}
    # ... with the compiled attention of before (ATen SDPA at every site): what the elementwise path gains
    - {name: compile fp32 2 ranks batch-partner sdpa (gloo DDP), dtype: float32, threads: 1, ranks: 2, compile: true,
       delta_source: batch_partner, compiled_attention: sdpa}
    - {name: compile fp32 batch-partner, dtype: float32, threads: 1, ranks: 1, compile: true,
       delta_source: batch_partner}
    - {name: compile fp32 batch-partner sdpa, dtype: float32, threads: 1, ranks: 1, compile: true,
       delta_source: batch_partner, compiled_attention: sdpa}
