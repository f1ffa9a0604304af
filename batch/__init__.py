"""The batch engine: fdm's engine core and agent's controllers in one process, no sockets."""
