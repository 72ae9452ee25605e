"""The command line (``lac``) and the demo: glue over every stage and over ``lac.export``, so they stand above
both. ``main`` is the entry point; ``act`` the eval and export commands; ``bench`` the latency commands; ``zoo``
the zoo; ``reference`` writes docs/cli.md; ``demo``
the ``lac demo`` walk-through."""
