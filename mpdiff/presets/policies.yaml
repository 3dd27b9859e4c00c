# Policy profiles. The config dataclasses' defaults are the `paper` profile: exactly the hyperparameters of the
# authors' configurations (reference-mpd.md §3.3 and §10). The other profiles override only what they list.
#
# cpu: a model for 2-core machines. The transformer has 4 layers of width 128 (MPD about 1.3 M parameters
#      against 7.4 M, see README) and the U-Net levels of 64/128/256 channels; with batch 64 a
#      task x policy x seed run fits in well under an hour on 2 cores.
#      - MPD: dropout 0.1 (at this size the paper's 0.3 mostly slows learning); lr 5e-4 after 500 warm-up
#        steps; ProDMP basis columns scaled to peak 1 (auto_scale_basis: the raw weight columns peak near 0.01,
#        so the head would otherwise output weights in the hundreds).
#      - BESO and DP-T: bidirectional attention over the action tokens (`net.causal: false`; every action token
#        is read out, and causally the executed first tokens could not see the later ones), lr 5e-4 after 500
#        warm-up steps, and a LayerNorm on the cross-attention memory (`net.memory_norm`: with the N(0, 0.02)
#        init the few observation features reach it at the 1e-3 scale). BESO without dropout, regressing on the
#        EDM target (`loss_weighting: edm`, the original BESO's) with its noise levels (ln sigma centred on
#        ln sigma_data = ln 0.5, sigma_max 1); DP-T with dropout 0.1, which measured better than
#        none on BTM.
#      - The authors' variants are one option away: `--net.causal=true`, `--net.memory_norm=false`,
#        `--loss_weighting=none`, `--optim.lr=1e-4`. Why each choice, with its measurements:
#        docs/experiments/learning.md.
#      Cameras (`mpdiff train --obs rgb`): frames resized to 96 and cropped to 84 (the paper: 256 and 224), through a
#      ResNet-18 of a quarter of the width (stem 16 channels, 0.7 M parameters with its keypoint head), so that
#      5000 steps fit in about an hour on one core (benchmarks/images.py, docs/experiments/images.md).
# tiny: for tests only; a few seconds of training. The same policy recipes as cpu; cameras at 72 -> 64 through a
#      ResNet-18 of a quarter of the width (16 stem channels).
mpd:
  paper: {}
  cpu:
    images: {resize: [96, 96], crop: [84, 84], width: 16}
    net: {n_layers: 4, d_model: 128, dropout_attn: 0.1}
    unet: {down_dims: [64, 128, 256], step_embed_dim: 64}
    prodmp: {auto_scale_basis: true}
    optim: {batch_size: 64, lr: 0.0005}
  tiny:
    images: {resize: [72, 72], crop: [64, 64], width: 16, features: 32}
    net: {n_layers: 2, d_model: 64, n_heads: 4, dropout_attn: 0.0}
    mlp: {width: 128, n_blocks: 2, cond_dim: 64}
    unet: {down_dims: [16, 32, 64], step_embed_dim: 16}
    prodmp: {auto_scale_basis: true}
    optim: {batch_size: 64, warmup_steps: 20, lr: 0.001}
beso:
  paper: {}
  cpu:
    images: {resize: [96, 96], crop: [84, 84], width: 16}
    net: {n_layers: 4, d_model: 128, dropout_attn: 0.0, causal: false, memory_norm: true}
    loss_weighting: edm
    diffusion: {loc: -0.6931471805599453, sigma_max: 1.0}
    optim: {batch_size: 64, lr: 0.0005, warmup_steps: 500}
  tiny:
    images: {resize: [72, 72], crop: [64, 64], width: 16, features: 32}
    net: {n_layers: 2, d_model: 64, n_heads: 4, dropout_attn: 0.0, causal: false, memory_norm: true}
    loss_weighting: edm
    diffusion: {loc: -0.6931471805599453, sigma_max: 1.0}
    optim: {batch_size: 64, warmup_steps: 20, lr: 0.001}
dp_t:
  paper: {}
  cpu:
    images: {resize: [96, 96], crop: [84, 84], width: 16}
    net: {n_layers: 4, d_model: 128, dropout_attn: 0.1, causal: false, memory_norm: true}
    optim: {batch_size: 64, lr: 0.0005, warmup_steps: 500}
  tiny:
    images: {resize: [72, 72], crop: [64, 64], width: 16, features: 32}
    net: {n_layers: 2, d_model: 64, n_heads: 4, dropout_attn: 0.0, causal: false, memory_norm: true}
    optim: {batch_size: 64, warmup_steps: 20, lr: 0.001}
dp_c:
  paper: {}
  cpu:
    images: {resize: [96, 96], crop: [84, 84], width: 16}
    net: {down_dims: [64, 128, 256], step_embed_dim: 64}
    optim: {batch_size: 64}
  tiny:
    images: {resize: [72, 72], crop: [64, 64], width: 16, features: 32}
    net: {down_dims: [16, 32, 64], step_embed_dim: 16}
    optim: {batch_size: 64, warmup_steps: 20, lr: 0.001}
