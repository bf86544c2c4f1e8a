"""The one ``guardvla`` command; each subcommand is a thin function over the library."""
