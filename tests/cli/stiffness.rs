//! CLI tests of the stiffness subcommands.
