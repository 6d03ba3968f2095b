"""Flight data: recorded TOA logs (`locate`) and the real-time step (`plan`)."""
