//! Links the system OpenBLAS (Debian `libopenblas-dev`), which provides the BLAS and
//! LAPACK routines that Clarabel's PSD cone calls.
fn main() {
    // Without this line cargo reruns the script (and rebuilds the crate) whenever any
    // file of the package changes.
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rustc-link-lib=openblas");
}
