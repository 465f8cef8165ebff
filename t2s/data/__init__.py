"""Data: readers for the View-of-Delft / Talk2Sensors layout and our synthetic benchmark."""
