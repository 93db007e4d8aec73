"""What the ground truth says about views of the pose lattice: the sets of surface points each view
sees (:mod:`nbp.oracle.views`) and the true value map, the coverage gain of every path the agent can
take from where it stands (:mod:`nbp.oracle.value`). The ``oracle`` policy plans with them, and
training can take its value labels from them."""
