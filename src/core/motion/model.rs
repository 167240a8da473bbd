//! The invertible coupling-layer network G (eq. 6-10) and the trained motion model.
