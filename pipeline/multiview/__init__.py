"""Several panoramas of one room: registration without poses (`register`), the views of a scene folder (`views`)."""
