"""Standard-library helpers that every package of the project may import (it imports none of ours):
strict config keys, atomic file writes and one-line error text."""
