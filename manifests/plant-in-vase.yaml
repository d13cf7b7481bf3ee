# The plant-in-vase task, as `spot-pipeline synth plant-in-vase` lays out its folders.
task: plant-in-vase
description: put the plant in the vase
objects:
  source: {name: plant, scan: scans/plant_scan}
  target: {name: vase, scan: scans/vase_scan, symmetry: z}
demos: [demos/*]
