from opticnav.cli.main import entry

entry()
