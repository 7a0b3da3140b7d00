# Inspection at the target: the motions a bronchoscopist adds on arrival, for testing a localizer on
# more than straight insertion. Down to the target at 6 mm/s, stop and look (1 s), roll a quarter turn
# each way at 45 deg/s (the roll servo's full rate is 90 deg/s), a small lateral tremor of the tip (3 deg
# at 2 Hz for 2 s), back out to the parent node at 6 mm/s and down again to the target.
name: inspect
description: to the target, pause, roll both ways, lateral jitter, retract to the parent, back to the target
segments:
  - {type: advance, to: target, speed_mm_s: 6}
  - {type: pause, duration_s: 1}
  - {type: roll, angle_deg: 90, rate_deg_s: 45}
  - {type: roll, angle_deg: -90, rate_deg_s: 45}
  - {type: jitter, amplitude_deg: 3, frequency_hz: 2, duration_s: 2}
  - {type: retract, to: parent, speed_mm_s: 6}
  - {type: advance, to: target, speed_mm_s: 6, dwell_s: 1}
