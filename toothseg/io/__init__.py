"""File formats: meshes (STL, PLY, OBJ, OFF, GLB, VTP), CT volumes, Teeth3DS JSON and GLB export."""
