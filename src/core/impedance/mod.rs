//! Variable-impedance learning: stiffness labels, GMR baseline, encoder and encoder-decoder.
