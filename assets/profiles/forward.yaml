# Forward-only sequence, as in BronchoTop-Sim: straight down to the target at 40 % of the full insertion
# speed (6 mm/s: some 700-1000 frames for a level 3-4 target), going on along the target branch until
# the tip has been in the target for one second, so that every sequence ends well inside its target.
name: forward
description: straight to the target at 6 mm/s, then one second in it
segments:
  - {type: advance, to: target, speed_mm_s: 6, dwell_s: 1}
