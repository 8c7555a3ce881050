"""Example methods of docs/writing-a-method.md, one of each kind; the test suite registers and runs them."""
