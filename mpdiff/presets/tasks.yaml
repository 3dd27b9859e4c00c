# Per-task refinements: `policy` overrides per policy name (applied to every profile), `policy_by_profile` per
# profile and policy name (applied after `policy`), `train` per profile (fields of TrainConfig). Inside a policy's
# refinement, `data` refines the dataset description (DatasetSpec) and `train` the training loop for that policy
# alone (after the task's `train`).
#
# oa: N 12 ProDMP basis functions at dt 1/30 s, as the authors' obstacle-avoidance config (reference-mpd.md §1.9).
#     cpu: every policy trains 20000 steps, re-plans after 6 of its 12 steps, and keeps as `best` the checkpoint
#     with the highest success rate x min(1, mode entropy / 0.7) in 48 closed-loop episodes every 1000 steps.
#     MPD uses Diffusion Policy's 1-D U-Net (64/128/256) read out linearly as the ProDMP parameters and seeing the
#     ProDMP's start, at lr 1e-4, with noise levels for the scale of the chunks (sigma in [0.01, 2], training
#     median 0.14, 5 Euler steps). The measurements: docs/experiments/obstacle-avoidance.md.
oa:
  policy:
    mpd:
      prodmp: {num_basis: 12}
  policy_by_profile:
    cpu:
      mpd:
        backbone: unet
        condition_on_init: true
        optim: {lr: 1.0e-4}
        diffusion: {sigma_min: 0.01, sigma_max: 2.0, loc: -2.0, scale: 1.0, num_steps: 5}
        t_act: 6
      beso: {t_act: 6}
      dp_t: {t_act: 6}
      dp_c: {t_act: 6}
  train:
    cpu: {steps: 20000, eval_every: 1000, eval_episodes: 48}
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
