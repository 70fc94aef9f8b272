"""One module per `canopy` subcommand; each defines `register(subparsers)`.

The CLI imports every module here to build its parser, so a module imports at its top only what
`register` needs (argparse, canopy.errors): its command's work, and the optional extras that work may
need (sim, recon, train, ground), is imported inside the function that runs it, so that `canopy --help`
stays fast and a command runs on a machine that has only its own extras (the vehicle has no sim).
"""
