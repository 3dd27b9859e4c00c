# Policy profiles. The config dataclasses' defaults are the `paper` profile: exactly the hyperparameters of the
# authors' configurations (reference-mpd.md §3.3 and §10). The other profiles override only what they list.
#
# cpu: a model for 2-core machines. The transformer has 4 layers of width 128 (MPD about 1.2 M parameters
#      against 7.4 M, see README) and the U-Net levels of 64/128/256 channels; with batch 64 a
#      task x policy x seed run fits in well under an hour on 2 cores. Dropout 0.1 for MPD: with 4x fewer weights
#      the paper's 0.3 mostly slows learning. None for BESO: on BTM it succeeded 261/300 without dropout against
#      221/300 with 0.1 (three seeds each); DP-T keeps 0.1 (270/300 without it against 277/300 on BTM).
#      MPD's ProDMP basis columns are scaled to peak 1 (auto_scale_basis): the raw weight columns peak near 0.01,
#      so the head must otherwise output weights in the hundreds. On the bimodal test task the tiny model's
#      median sample error after 400 steps fell from 0.18 to 0.09 with it (see issue #2 note).
#      BESO and DP-T attend bidirectionally over their action tokens (`net.causal: false`; the authors' causal
#      attention is `--net.causal=true`): every action token is read out, and with causal attention the executed
#      first tokens cannot see the later ones. BESO regresses on the EDM target (`loss_weighting: edm`, the
#      original BESO's; the MPD authors' plain MSE of D is `none`) with its noise levels (ln sigma centred on
#      ln sigma_data = ln 0.5, sigma_max 1). BESO and DP-T train at lr 5e-4 after 500 warm-up steps (the authors
#      give both the same optimiser), MPD at 5e-4 after its 500: at the authors' 1e-4 they are far from converged
#      within a CPU budget. BESO and DP-T put a LayerNorm on their cross-attention memory (`net.memory_norm`; the
#      authors' has none, `--net.memory_norm=false`): with the N(0, 0.02) init a few observation features reach
#      it at the 1e-3 scale. DP-T then succeeded 300/300 on BTM (three seeds) against 277/300, and 292/300 against
#      104/200 on RT (three and two seeds); BESO 286/300 against 261/300 on BTM (three seeds).
#      Measured in docs/experiments/learning.md.
#      Cameras (`mpdiff train --obs rgb`): frames resized to 96 and cropped to 84 (the paper: 256 and 224), through a
#      ResNet-18 of a quarter of the width (stem 16 channels, 0.7 M parameters with its keypoint head): an MPD
#      training step at batch 64 takes 0.66 s on one AMD EPYC thread against 2.0 s at half and 6.8 s at the full
#      width, so 5000 steps fit in about an hour (benchmarks/images.py, 2026-12-17).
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
