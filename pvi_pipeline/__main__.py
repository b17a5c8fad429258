"""`python -m pvi_pipeline ...` (used by torchrun: `torchrun -m pvi_pipeline train ...`)."""

from pvi_pipeline.cli import main

if __name__ == "__main__":
    main()
