# BiView-Touch "small" config: same architecture, sized to pretrain on a 2-core CPU in well under
# an hour and to infer in a few ms. The shipped checkpoint uses it. Measured choices (see README):
# 10-frame segments (P = 6) and 2 heads halve the cost of the per-taxel cross-time attention,
# which dominates on CPU (thousands of tiny sequences), at the same width as before.
name: small
window: 60            # T, frames per window
patch_len: 10         # CrossFormer segment length -> P = window / patch_len = 6
d_e: 48               # encoder width
d_d: 48               # decoder width
enc_heads: 2
dec_heads: 2
tsa_blocks: 2         # two-stage-attention blocks in the taxel encoder
cross_taxel: router   # full | router (CrossFormer router attention for the cross-taxel stage)
routers: 6            # router tokens per patch (router variant only)
region_layers: 1      # factorized temporal + region attention layers after region pooling
dec_blocks: 2
mlp_ratio: 2.0
dropout: 0.0
fourier_bands: 8      # gamma(u_r): sin/cos at 2^k * pi * u / fourier_extent, k < fourier_bands
fourier_extent: 0.2   # metres; canonical coordinates are divided by this before the Fourier map
predictor_hidden: 96
decoder: cross        # cross (BiView-Touch) | dense (dense fusion) | within (within-hand EMA baseline)
heads:
  param_budget: 60000           # ~parameters per readout task
  horizons_ms: [100, 250, 500, 1000]
  rate_hz: 60.0
