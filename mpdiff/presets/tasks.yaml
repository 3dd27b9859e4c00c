# Per-task refinements: `policy` overrides per policy name (applied to every profile), `policy_by_profile` per
# profile and policy name (applied after `policy`), `train` per profile (fields of TrainConfig).
#
# oa: N 12 ProDMP basis functions at dt 1/30 s, as the authors' obstacle-avoidance config (reference-mpd.md §1.9).
#     cpu MPD (issue #6 notes, README "Obstacle avoidance"): with the authors' transformer and noise levels it
#     succeeded 0/48 after 5000 steps and collapsed to one mode after 20000. Given the ProDMP's start, the
#     demonstrated chunks vary by about 0.1 normalised units, so:
#     - noise levels for that scale: sigma in [0.01, 2], training density median 0.14 (loc -2, scale 1), 5 steps;
#     - Diffusion Policy's 1-D U-Net (64/128/256 channels) as the backbone, its output chunk read out linearly as
#       the ProDMP parameters, seeing the ProDMP's start (init_pos, init_vel) too, at the authors' lr 1e-4: seeds
#       0, 1 and 2 succeeded in 93, 95 and 93 % of 192 episodes (mode entropy 0.82-0.85), the FiLM-MLP backbone
#       (`backbone: mlp`, lr 1e-3, the previous recipe) in 91, 64 and 70 %, the cpu transformer far less; a step
#       costs about twice the MLP's, and the MLP's motion was smoother (jerk 0.33 against 0.61-0.66 times the
#       demonstrations');
#     - re-planning after 6 of the 12 predicted steps (t_act 6, every policy on oa with cpu): in 192 episodes
#       three of four MPD checkpoints did better than with t_act 12 (84, 90, 65 % against 61, 74, 62 %), one worse
#       (52 against 57 %); DP-C 45/48 against 35/48;
#     - 20000 steps (every policy trains the same number of steps on a task and profile);
#     - `best` is the checkpoint with the highest success rate x min(1, mode entropy / 0.7) in 48 closed-loop
#       episodes, evaluated every 1000 steps
#       (the authors also select by rollouts, reference-mpd.md §3.6): the success of checkpoints 1000 steps
#       apart differs by 10-30 points, which the validation loss does not show.
oa:
  policy:
    mpd:
      prodmp: {num_basis: 12}
  policy_by_profile:
    cpu:
      mpd:
        backbone: unet
        condition_on_init: true
        diffusion: {sigma_min: 0.01, sigma_max: 2.0, loc: -2.0, scale: 1.0, num_steps: 5}
        t_act: 6
      beso: {t_act: 6}
      dp_t: {t_act: 6}
      dp_c: {t_act: 6}
  train:
    cpu: {steps: 20000, eval_every: 1000, eval_episodes: 48}
# btm, rt: every cpu policy re-plans after 6 of its 12 steps (t_act 6). With the demonstrations padded
#     (mpdiff demos writes pad_start 2, pad_end 11), MPD on BTM succeeded in 93 of 100 held-out episodes with
#     t_act 6 against 84 with 12 (cpu, seed 0; docs/experiments/learning.md): the markers must end within 3 mm
#     of their targets, and re-planning corrects the last approach.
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
