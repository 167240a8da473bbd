//! Motion figures (paper Fig. 6-8) and Table 1.
