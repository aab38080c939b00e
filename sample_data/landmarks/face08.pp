<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-42.650070" y="-126.587388" z="55.302704" active="1" name="chin"/>
 <point x="-54.148879" y="-67.718301" z="69.182136" active="1" name="mouth_left"/>
 <point x="-4.967958" y="-79.597386" z="67.879608" active="1" name="mouth_right"/>
 <point x="-20.364299" y="-46.264148" z="93.453134" active="1" name="nose_tip"/>
 <point x="-53.779075" y="1.430982" z="58.916840" active="1" name="left_eye_left"/>
 <point x="-27.577484" y="-7.223812" z="70.630827" active="1" name="left_eye_right"/>
 <point x="-12.388112" y="-8.537526" z="78.858762" active="1" name="nose_bridge"/>
 <point x="0.419497" y="-14.136112" z="69.864308" active="1" name="right_eye_left"/>
 <point x="29.041955" y="-19.684931" z="53.718053" active="1" name="right_eye_right"/>
</PickedPoints>
