"""The hardware path: CAN motor protocol and array, Vive tracker, safety layer, hardware backend, and
an emulated Daisy on the bus. See each module's docstring; ``make_hardware_backend`` is the entry."""
