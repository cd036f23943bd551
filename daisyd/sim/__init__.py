"""The simulated Daisy: a PyBullet model generated from :mod:`daisyd.robot` and a backend over it."""
