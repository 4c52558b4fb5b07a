"""The wire: the transport (zenoh, or in memory), the key space, the frame protocol, access control and the router."""
