//! Links the system OpenBLAS (Debian `libopenblas-dev`), which provides the BLAS and
//! LAPACK routines that Clarabel's PSD cone calls.
fn main() {
    println!("cargo:rustc-link-lib=openblas");
}
