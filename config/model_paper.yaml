# BiView-Touch "paper" config: the seed's widths (d_e=192, d_d=128, 2 two-stage-attention blocks,
# 4 decoder blocks, P=12 patches of 5 frames). ~4.7 M parameters.
name: paper
window: 60            # T, frames per window
patch_len: 5          # CrossFormer segment length -> P = window / patch_len = 12
d_e: 192              # encoder width
d_d: 128              # decoder width
enc_heads: 8
dec_heads: 8
tsa_blocks: 2         # two-stage-attention blocks in the taxel encoder
cross_taxel: router   # full | router (CrossFormer router attention for the cross-taxel stage)
routers: 10           # router tokens per patch (router variant only)
region_layers: 1      # factorized temporal + region attention layers after region pooling
dec_blocks: 4
mlp_ratio: 4.0
dropout: 0.0
fourier_bands: 8      # gamma(u_r): sin/cos at 2^k * pi * u / fourier_extent, k < fourier_bands
fourier_extent: 0.2   # metres; canonical coordinates are divided by this before the Fourier map
predictor_hidden: 256
decoder: cross        # cross (BiView-Touch) | dense (dense fusion) | within (within-hand EMA baseline)
heads:
  param_budget: 193000          # ~parameters per readout task (seed: 193K)
  horizons_ms: [100, 250, 500, 1000]
  rate_hz: 60.0
