"""Learning the primitives: SAC with a KL penalty (:mod:`.sac`), the paper's rewards (:mod:`.rewards`),
durable sample storage (:mod:`.storage`), the training protocol as a session any control loop can
drive (:mod:`.train`) and the simulator evaluation (:mod:`.evaluate`)."""
