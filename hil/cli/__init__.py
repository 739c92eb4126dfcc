"""The `cartpole-hil` command line: main (the subcommand table, error mapping) and one module per command."""
