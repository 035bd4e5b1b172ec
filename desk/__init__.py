"""The help desk: a person answers each help request (docs/desk.md)."""
