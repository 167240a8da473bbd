//! Field-standard trajectory metrics: SEA, DTW, velocity RMSE, smoothness, convergence.
