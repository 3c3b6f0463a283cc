"""One module per page of the app (``pages/*.py``): the panels each page draws."""
