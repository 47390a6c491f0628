"""Standard-library helpers that every package of the project may import (it imports none of ours):
strict config keys, atomic file writes, one-line error text and the console-command wrapper."""
