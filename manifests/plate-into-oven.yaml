# The plate-into-oven task, as `spot-pipeline synth plate-into-oven` lays out its folders.
task: plate-into-oven
description: slide the plate into the oven
objects:
  source: {name: plate, scan: scans/plate_scan, symmetry: z}
  target: {name: oven, scan: scans/oven_scan}
demos: [demos/*]
