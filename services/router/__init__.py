"""The rig's Zenoh router: the rendezvous every peer connects to (ARCHITECTURE §4)."""
