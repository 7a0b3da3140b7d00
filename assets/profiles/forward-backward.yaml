# Forward-backward sequence, as in real bronchoscopies: first into a sibling branch off the path (the
# detour) down to 2 mm from the middle of its labelled part, then to the target. The oracle backs out of
# the detour to the branching point by itself (at full retraction speed, 15 mm/s) because the route to
# the target runs behind the camera, and goes down. One second in the target at the end.
name: forward-backward
description: into the detour branch, back to the branching point, down to the target at 6 mm/s
segments:
  - {type: advance, to: detour, speed_mm_s: 6, within_mm: 2}
  - {type: advance, to: target, speed_mm_s: 6, dwell_s: 1}
