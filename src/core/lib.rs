//! impedance-lfd core: data, motion and impedance learning, robot model, metrics and
//! figures. Pure Rust with no game engine, so it builds and tests on its own
//! (`cargo test -p impedance-lfd-core`).

pub mod comanipulation_figure;
pub mod fsutil;
pub mod gmm;
pub mod impedance;
pub mod lasa;
pub mod limits;
pub mod matfile;
pub mod metrics;
pub mod motion;
pub mod mutation;
pub mod phase_reference;
pub mod plot;
pub mod protocol;
pub mod recording;
pub mod robot;
pub mod skill;
pub mod take_check;

#[cfg(test)]
mod architecture_tests {
    /// `src/core` must never depend on or name the game engine, so it stays buildable and
    /// testable on its own (a deny-list check, as rapier's CI keeps).
    #[test]
    fn core_never_names_the_engine() {
        let forbidden = ["be", "vy"].concat();
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut stack = vec![root.to_owned()];
        let mut checked = 0;
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    stack.push(path);
                } else if path.extension().is_some_and(|e| e == "rs" || e == "toml") {
                    let text = std::fs::read_to_string(&path).unwrap().to_lowercase();
                    assert!(
                        !text.contains(&forbidden),
                        "{} names {forbidden}",
                        path.display()
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked >= 5, "only {checked} files checked");
    }
}
