"""chaser: the ``chaser`` command line that ties the services together."""
