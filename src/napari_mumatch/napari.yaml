name: napari-mumatch
display_name: muMatch shape correspondence
contributions:
  commands:
    - id: napari-mumatch.sample_limb_buds
      python_name: napari_mumatch._sample_data:limb_buds
      title: Sample limb-bud label volume
    - id: napari-mumatch.sample_cells
      python_name: napari_mumatch._sample_data:cells
      title: Sample cell label volume
    - id: napari-mumatch.get_reader
      python_name: napari_mumatch._reader:get_reader
      title: Open a surface mesh
    - id: napari-mumatch.write_surface
      python_name: napari_mumatch._writer:write_surface
      title: Save a Surface layer as a mesh
    - id: napari-mumatch.groom_widget
      python_name: napari_mumatch._widgets.groom:GroomWidget
      title: Surfaces from labels
    - id: napari-mumatch.match_widget
      python_name: napari_mumatch._widgets.match:MatchWidget
      title: Match to reference
    - id: napari-mumatch.inspector_widget
      python_name: napari_mumatch._widgets.inspector:InspectorWidget
      title: Correspondence inspector
    - id: napari-mumatch.analysis_widget
      python_name: napari_mumatch._widgets.analysis:AnalysisWidget
      title: Shape analysis
    - id: napari-mumatch.morph_widget
      python_name: napari_mumatch._widgets.morph:MorphWidget
      title: Morph
  readers:
    - command: napari-mumatch.get_reader
      filename_patterns: ["*.ply", "*.obj", "*.off", "*.stl", "*.vtk", "*.vtp"]
      accepts_directories: false
  writers:
    - command: napari-mumatch.write_surface
      layer_types: ["surface"]
      filename_extensions: [".ply", ".obj"]
      display_name: mesh (per-vertex values kept in PLY)
  sample_data:
    - command: napari-mumatch.sample_limb_buds
      key: limb_buds
      display_name: Limb buds (8 objects, two groups)
    - command: napari-mumatch.sample_cells
      key: cells
      display_name: Cells (label volume)
  widgets:
    - command: napari-mumatch.groom_widget
      display_name: Surfaces from labels
    - command: napari-mumatch.match_widget
      display_name: Match to reference
    - command: napari-mumatch.inspector_widget
      display_name: Correspondence inspector
    - command: napari-mumatch.analysis_widget
      display_name: Shape analysis
    - command: napari-mumatch.morph_widget
      display_name: Morph
  menus:
    # Labels -> Surface layers is a layer-type conversion (NAP-6 contributable menu).
    napari/layers/layer_type:
      - command: napari-mumatch.groom_widget
