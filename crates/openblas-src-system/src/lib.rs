//! A source of BLAS and LAPACK: the system OpenBLAS, linked by the build script.
#![no_std]
