"""One module per `cvml` subcommand (see cvmljax/cli.py for the protocol)."""
