//! The original SDS-EF baseline: velocity matching through the Jacobian of G.
