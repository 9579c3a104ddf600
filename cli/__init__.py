"""The ``aerotri`` command line: the one package that may import api, service and workers."""
