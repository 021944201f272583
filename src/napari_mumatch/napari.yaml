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
  sample_data:
    - command: napari-mumatch.sample_limb_buds
      key: limb_buds
      display_name: Limb buds (8 objects, two groups)
    - command: napari-mumatch.sample_cells
      key: cells
      display_name: Cells (label volume)
