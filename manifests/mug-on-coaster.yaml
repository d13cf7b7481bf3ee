# The mug-on-coaster task, as `spot-pipeline synth mug-on-coaster` lays out its folders.
task: mug-on-coaster
description: put the mug on the coaster
objects:
  source: {name: mug, scan: scans/mug_scan}
  target: {name: coaster, scan: scans/coaster_scan, symmetry: z}
demos: [demos/*]
