"""System identification from recorded digs (planned; see the project issues)."""
