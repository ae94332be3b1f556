# `biview-touch bench` defaults (inference latency / throughput benchmark).
configs: [paper, small]     # model configs (config/model_<name>.yaml) to measure
dtypes: [float32, bfloat16]
batch_sizes: [1, 8]         # batch 1 = online latency; >1 = offline throughput
warmup_iters: 3
min_iters: 5
max_seconds: 4.0            # per cell: stop after this much measured time once min_iters ran
roofline_matmul_n: 1024     # square matmul size for the measured fp32 / bf16 roofline
roofline_seconds: 1.0
