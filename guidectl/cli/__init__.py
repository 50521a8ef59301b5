"""Command-line front ends (argparse). Printing to stdout is allowed here only."""
