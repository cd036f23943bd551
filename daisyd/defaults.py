"""The paper's protocol constants, in one place. Layers take these as defaults and accept overrides."""

#: Learning samples per primitive cycle (the paper: 100).
SAMPLES_PER_CYCLE = 100
#: Cycles per training iteration (the paper: 10, so 1,000 samples per iteration).
CYCLES_PER_ITERATION = 10
#: Cycle period while training (s). The paper trains slower than it tests, for the robot's safety;
#: in the simulator a gait learned at 2 s and played at the 1 s test period got slower at 1 s while
#: it got faster at 2 s (what was optimised was not what was measured), so daisyd trains at the test
#: period. On the robot a slower period is one argument away (``daisyd train --train-period``).
TRAIN_PERIOD_S = 1.0
#: Cycle period when the primitives are played for evaluation, coarse models and planning (s).
TEST_PERIOD_S = 1.0
#: Cycles measured when a primitive is evaluated (after a warm-up cycle); the targets' figures
#: (speed, drift, turn per cycle, tilt) are those of this many cycles.
TEST_CYCLES = 10
#: Control ticks per second of the simulated robot (one PyBullet step per tick).
SIM_RATE_HZ = 240.0
#: Control ticks per second on the hardware.
HARDWARE_RATE_HZ = 200.0
#: Planner horizon (the paper: 3, so 4^3 = 64 sequences).
PLANNER_HORIZON = 3
