# Training paraphrases of the five default tasks' instructions, for the
# instruction augmentation `data.augment.language` (model/src/augment.rs):
#
#   --set 'data.augment.language={paraphrases: configs/train/paraphrases-mt5.yml, p: 0.5, word_dropout: 0.1}'
#
# Keys are the dataset's instructions (metaworld_sim.INSTRUCTIONS, as recorded in
# meta/tasks.parquet). None of these strings is one of the robustness suite's
# held-out paraphrases (nodes/metaworld-sim/perturb.py PARAPHRASES) or a training
# instruction: tests/python/test_paraphrases.py checks both.
move the gripper to the goal position:
  - reach for the goal with the gripper
  - go to the goal point
  - take the arm over to the marked spot
  - position the gripper on the goal
push the puck to the goal:
  - shove the puck toward the goal
  - nudge the puck along onto the target spot
  - get the puck to the goal without lifting it
  - drive the puck over the table to the goal
pick up the puck and place it at the goal:
  - take the puck and drop it on the goal
  - carry the puck over to the goal
  - raise the puck and move it to the target spot
  - pick the puck and leave it on the goal
pull the drawer open:
  - draw the drawer out
  - open up the drawer
  - pull on the drawer handle until it opens
  - get the drawer open
press the button down from above:
  - hit the button from above
  - press down the button
  - tap the button from overhead
  - push the top button down
