//! Kernelized movement primitives (Huang et al. 2019), the Table 1 baseline.
