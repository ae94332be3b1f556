# Inference runtimes behind the Predictor (biview_touch_ros/serving/runtimes.py; keys: runtime_settings.py).
# Every runtime is checked at configure time against eager fp32 on the checkpoint's reference
# window (stored in the checkpoint, or derived from its input statistics for older files); a max
# abs difference above its tolerance refuses it (an explicitly requested runtime is an error,
# `auto` skips it and says why). fp32 runtimes agree with eager to ~1e-6; bf16 ones (the shipped
# small model, 64 validation windows) differ by up to 0.05 in a phase probability (median 0.016)
# and 0.09 N in force, so the bf16 tolerances sit above that and far below a broken runtime
# (max-autotune fp32 was measured 0.35 off once).
tolerances:
  torch:                      # eager; bfloat16 = autocast (matmuls in bf16, the rest fp32)
    float32: {probability: 1.0e-4, force_n: 1.0e-3}
    bfloat16: {probability: 0.1, force_n: 0.3}
  torch-compile:              # torch.compile (inductor)
    float32: {probability: 1.0e-4, force_n: 1.0e-3}
    bfloat16: {probability: 0.1, force_n: 0.3}
  openvino:                   # OpenVINO CPU plugin, INFERENCE_PRECISION_HINT f32 / bf16
    float32: {probability: 1.0e-4, force_n: 1.0e-3}
    bfloat16: {probability: 0.1, force_n: 0.3}

# runtime: auto -> each candidate is built (cached on disk), checked, and timed on the reference
# window at batch 1; the fastest passing one serves. torch-compile is left out by default: its
# first compilation takes minutes on a small CPU (later runs reuse the on-disk inductor cache);
# add `- {runtime: torch-compile, dtype: auto}` to try it.
auto:
  candidates:
    - {runtime: openvino, dtype: auto}   # auto: bfloat16 where the CPU has AMX / AVX512-BF16, else float32
    - {runtime: torch, dtype: float32}
  warmup_iterations: 2
  timing_iterations: 5

torch_compile:
  mode: default               # default | reduce-overhead | max-autotune | max-autotune-no-cudagraphs
  freezing: true              # fold the weights into the graph (inference only)

cache_dir: ""                 # "" = $BIVIEW_TOUCH_CACHE_DIR, else $XDG_CACHE_HOME/biview_touch_ros, else ~/.cache/biview_touch_ros
