# The pour-water task, as `spot-pipeline synth pour-water` lays out its folders.
task: pour-water
description: pour water from the kettle into the mug
objects:
  source: {name: kettle, scan: scans/kettle_scan}
  target: {name: mug, scan: scans/mug_scan}
demos: [demos/*]
