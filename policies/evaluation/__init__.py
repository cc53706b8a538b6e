"""Evaluation: `evaluate` flies episodes and scores them under one `protocol`; `swarm` its
swarm tasks, `odometry` the Fig. 5 comparison (the state estimate it feeds:
`state_estimate`), `compare` the three training methods under one sample budget
(Fig. 6E); `figures` and `video` draw what they are given."""
