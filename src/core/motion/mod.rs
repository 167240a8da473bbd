//! Motion learning: the modified SDS-EF flow, modulation, and the baselines.
