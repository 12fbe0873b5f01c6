"""One module per command: ``add_parser(sub)`` declares its options, ``cmd_<name>(args)`` maps them onto the library."""
