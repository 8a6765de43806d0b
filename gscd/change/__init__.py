"""Change-detection algorithms as pure functions (2D masks, association, classification, ...).

Kept free of heavy imports: import the submodules you need."""
