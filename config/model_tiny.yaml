# BiView-Touch "tiny" config: for unit tests only (fast on 2 cores), same code path.
name: tiny
window: 60            # T, frames per window
patch_len: 10         # CrossFormer segment length -> P = window / patch_len = 6 (the small config's layout)
d_e: 16               # encoder width
d_d: 16               # decoder width
enc_heads: 2
dec_heads: 2
tsa_blocks: 2         # two-stage-attention blocks in the taxel encoder
cross_taxel: router   # full | router (CrossFormer router attention for the cross-taxel stage)
routers: 4            # router tokens per patch (router variant only)
region_layers: 1      # factorized temporal + region attention layers after region pooling
dec_blocks: 2
mlp_ratio: 2.0
dropout: 0.0
fourier_bands: 4      # gamma(u_r): sin/cos at 2^k * pi * u / fourier_extent, k < fourier_bands
fourier_extent: 0.2   # metres; canonical coordinates are divided by this before the Fourier map
predictor_hidden: 32
decoder: cross        # cross (BiView-Touch) | dense (dense fusion) | within (within-hand EMA baseline)
heads:
  param_budget: 8000            # ~parameters per readout task
  horizons_ms: [100, 250, 500, 1000]
  rate_hz: 60.0
