# Per-task refinements: `policy` overrides per policy name (applied to every profile), `train` per profile.
# oa: N 12 ProDMP basis functions at dt 1/30 s, as the authors' obstacle-avoidance config (reference-mpd.md §1.9).
oa:
  policy:
    mpd:
      prodmp: {num_basis: 12}
