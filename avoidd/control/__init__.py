"""The operator's control surface of ``avoidd serve``: socket, protocol, client."""
