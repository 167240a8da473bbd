//! CLI tests of the robot subcommands.
