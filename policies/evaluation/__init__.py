"""Evaluation: `evaluate` flies episodes and scores them; `figures` draws the
trajectories and tables it is given."""
