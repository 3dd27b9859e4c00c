# Per-task refinements: `policy` overrides per policy name (applied to every profile), `policy_by_profile` per
# profile and policy name (applied after `policy`), `train` per profile (fields of TrainConfig). Inside a policy's
# refinement, `data` refines the dataset description (DatasetSpec) and `train` the training loop for that policy
# alone (after the task's `train`).
#
# oa: N 12 ProDMP basis functions at dt 1/30 s, as the authors' obstacle-avoidance config (reference-mpd.md §1.9).
#     cpu: every policy trains 40000 steps (the authors' budget was about 48k), re-plans after 6 of its 12 steps,
#     and keeps as `best` the checkpoint with the highest success rate x min(1, mode entropy / 0.7) in 48
#     closed-loop episodes every 2000 steps. MPD is the paper's transformer with one condition token of the
#     whole observation history (obs_tokens flat) and without the ProDMP's start in it, a LayerNorm on its memory,
#     no dropout, lr 5e-4 with Adam betas (0.9, 0.95), gradients clipped at norm 1, windows padded as on BTM
#     (2 copies of the first step, 11 of the last), and noise levels for the scale of the chunks (sigma in
#     [0.01, 2], training median 0.14, 5 Euler steps). BESO and DP-T regress on the clean chunk as MPD does
#     (BESO precond trajectory: c_skip 0, c_out 1; DP-T ddpm prediction sample): on EDM's target and on the noise
#     their transformers average the ways (learning.md 1.6h). DP-T samples with 50 DDPM steps: at the paper's 5
#     even the ideal model of a two-way decision puts 15 % of its samples between the ways (learning.md 1.6g).
#     DP-T's windows are padded as MPD's: without, its clean-chunk model stopped 10 mm short of the line (1.6h).
#     The measurements: docs/experiments/learning.md (1.6d-1.6h); the U-Net MPD that preceded it:
#     docs/experiments/obstacle-avoidance.md.
oa:
  policy:
    mpd:
      prodmp: {num_basis: 12}
  policy_by_profile:
    cpu:
      mpd:
        obs_tokens: flat
        net: {memory_norm: true, dropout_attn: 0.0}
        optim: {betas: [0.9, 0.95]}
        diffusion: {sigma_min: 0.01, sigma_max: 2.0, loc: -2.0, scale: 1.0, num_steps: 5}
        t_act: 6
        data: {pad_start: 2, pad_end: 11}
        train: {grad_clip: 1.0}
      beso: {t_act: 6, precond: trajectory}
      dp_t: {t_act: 6, ddpm: {num_steps: 50, prediction: sample}, data: {pad_start: 2, pad_end: 11}}
      dp_c: {t_act: 6}
  train:
    cpu: {steps: 40000, eval_every: 2000, eval_episodes: 48}
# btm, rt, rt_wide: every cpu policy re-plans after 6 of its 12 steps: the BTM markers must end within 3 mm of their
#     targets, and re-planning corrects the last approach (docs/experiments/learning.md).
btm:
  policy_by_profile:
    cpu:
      mpd: {t_act: 6}
      beso: {t_act: 6}
      dp_t: {t_act: 6}
      dp_c: {t_act: 6}
rt:
  policy_by_profile:
    cpu:
      mpd: {t_act: 6}
      beso: {t_act: 6}
      dp_t: {t_act: 6}
      dp_c: {t_act: 6}
rt_wide:
  policy_by_profile:
    cpu:
      mpd: {t_act: 6}
      beso: {t_act: 6}
      dp_t: {t_act: 6}
      dp_c: {t_act: 6}
