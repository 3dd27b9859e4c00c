# Dataset descriptions per task (fields of mpdiff.data.spec.DatasetSpec). A dataset.yaml beside the data wins.
#
# oa: the authors' obstacle-avoidance demonstrations (reference-mpd.md §6.4): observations are the measured
#     end-effector position agent_pos, targets the commanded position `action`, 30 Hz. The authors normalise with
#     the workspace box, which the commanded actions exceed (up to 1.38); here min-max statistics come from the
#     training demonstrations, so the training actions span exactly [-1, 1].
oa:
  dt: 0.03333333333333333
  obs_keys: [agent_pos]
  action_key: action
  normalization: minmax
  val_fraction: 0.1
