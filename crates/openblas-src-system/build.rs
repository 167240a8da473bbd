//! Links the system OpenBLAS, which provides both BLAS and LAPACK.
fn main() {
    println!("cargo:rustc-link-lib=dylib=openblas");
}
