"""The engine's foundation: errors, the plugin registry and manager, what steps and devices
receive (contexts, the clock), what observers are told (events) and how they are called, and the
control socket's wire protocol. Imports nothing else of the engine but its public modules."""
