//! CLI tests of the motion subcommands.
