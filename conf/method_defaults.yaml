# What every method shares (conf/method/*.yaml include it; a method file sets only what differs):
# beta up-weights the top-p salient states (Eq. 7), D is the distillation distance.
beta: 2.0
p: 0.2
distance: l2
