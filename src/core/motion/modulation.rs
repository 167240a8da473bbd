//! Via points (eq. 11-13) and obstacle avoidance (eq. 14, Algorithm 1) without retraining.
